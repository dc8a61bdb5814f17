"""The protocol's products: a fixed seed gives identical tables (difficulty included), and
validation episodes are not test episodes."""

from __future__ import annotations

import json

import numpy as np
from hydra import initialize_config_dir

from tests.conftest import CONF_DIR, compose_config
from tmaze.difficulty import DIFFICULTY_KEYS
from tmaze.protocol import (
    CALIBRATION_SEEDS,
    REPORTED_SEEDS,
    evaluate_controllers,
    train_controllers,
)
from tmaze.stages import run_protocol

SMALL = [
    "env=A",
    "robot=sensors3",
    "protocol.reservoirs=2",
    "protocol.runs_per_reservoir=4",
    "demonstrator.n_demos=6",
    "model.nodes.reservoir.units=60",
    "tracking=off",
]


def tables(tmp_path, name: str, overrides: list[str]) -> tuple[dict, str]:
    cfg = compose_config("paper", overrides)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        run_protocol(cfg, overrides, tmp_path / name, progress=False)
    out = tmp_path / name
    return json.loads((out / "tables.json").read_text()), (out / "tables.md").read_text()


def test_a_fixed_seed_gives_identical_tables_with_their_difficulty(tmp_path):
    first, md = tables(tmp_path, "a", SMALL)
    again, md_again = tables(tmp_path, "b", SMALL)
    assert json.dumps(first, sort_keys=True) == json.dumps(again, sort_keys=True)
    assert md == md_again
    other, _ = tables(tmp_path, "c", [*SMALL, "seed=1"])
    assert json.dumps(first) != json.dumps(other)
    for cell in first["cells"]:
        assert set(cell["difficulty"]) == set(DIFFICULTY_KEYS)
        # the counts say what they count: each controller's dataset, and all of them pooled
        assert cell["demos"]["demos_per_reservoir"] == 6  # demonstrator.n_demos
        assert cell["demos"]["demos_total"] == 2 * 6  # both controllers' demonstrations
        assert "n_demos" not in cell["demos"]
        assert cell["demos"]["difficulty.cue_drive_rate"] > 0.9
    assert "**Task difficulty**" in md and "A, 3 sensors, demos (12: 6 per reservoir)" in md


def test_validation_episodes_are_not_test_episodes():
    cfg = compose_config("paper", SMALL)
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    test = evaluate_controllers(cfg, controllers, progress=False)
    cfg.protocol.split = "validation"
    validation = evaluate_controllers(cfg, controllers, progress=False)
    # same controllers and sign sides, other start poses and noise
    np.testing.assert_array_equal(test.sign_side, validation.sign_side)
    assert not np.isclose(test.trajectory[:, 0], validation.trajectory[:, 0]).all(axis=1).any()
    assert not set(CALIBRATION_SEEDS) & set(REPORTED_SEEDS)
