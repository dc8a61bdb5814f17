"""Stage plumbing: which cells a paper run covers for a given command line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import initialize_config_dir

from tests.conftest import CONF_DIR, compose_config
from tmaze.stages import cell_configs


def cells_for(overrides: list[str]) -> list[tuple]:
    cfg = compose_config("paper", overrides)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        configs = cell_configs(cfg, overrides)
    return [(c.env.name, c.robot.n_sensors, c.evaluator.sensor_noise, c) for c in configs]


def test_defaults_cover_the_papers_eight_cells():
    cells = cells_for([])
    assert [c[:3] for c in cells] == [
        (e, n, s) for e in ("A", "B") for n in (3, 7) for s in (0.01, 0.05)
    ]
    assert cells[-1][3].env.horizon == 46  # env B's own horizon, not A's


def test_explicit_axes_pin_the_cells_and_other_overrides_apply_to_all():
    cells = cells_for(["env=B", "robot=sensors3", "env.corridor_scale=3.0", "model=leaky_esn"])
    assert [c[:3] for c in cells] == [("B", 3, 0.01), ("B", 3, 0.05)]
    assert all(c[3].env.corridor_scale == 3.0 for c in cells)
    assert all(c[3].model.name == "leaky_esn" for c in cells)


@pytest.mark.parametrize("n", [5])
def test_a_sensor_count_without_its_own_file(n):
    cells = cells_for(["protocol.sensors=[5]", "protocol.envs=[A]", "protocol.noises=[0.01]"])
    assert [c[:3] for c in cells] == [("A", n, 0.01)]
    assert cells[0][3].robot.n_sensors == n


@pytest.mark.parametrize(
    "overrides",
    [[], ["experiment=best", "env.horizon=30"], ["evaluator.sensor_noise=0.03", "env=B"]],
)
def test_each_cell_equals_composing_it_with_its_own_overrides(overrides):
    """The cells are composed once per (env, sensors) and the noise set afterwards: the
    result is exactly what Hydra composes from the cell's full override list."""
    from hydra import compose
    from omegaconf import OmegaConf

    cfg = compose_config("paper", overrides)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        configs = cell_configs(cfg, overrides)
        kept = [o for o in overrides if o.split("=")[0] not in ("env", "evaluator.sensor_noise")]
        for c in configs:
            cell = [
                *kept,
                f"env={c.env.name}",
                f"robot=sensors{c.robot.n_sensors}",
                f"evaluator.sensor_noise={c.evaluator.sensor_noise}",
            ]
            full = compose(config_name="paper", overrides=cell)
            assert OmegaConf.to_container(c, resolve=True) == OmegaConf.to_container(
                full, resolve=True
            )
            assert OmegaConf.to_yaml(c) == OmegaConf.to_yaml(full)


def test_run_protocol_gives_the_same_outputs_in_any_number_of_worker_processes(tmp_path):
    from hydra import initialize_config_dir

    from tmaze.stages import run_protocol

    small = [
        "protocol.reservoirs=2",
        "protocol.runs_per_reservoir=4",
        "demonstrator.n_demos=6",
        "model.nodes.reservoir.units=30",
        "tracking=off",
    ]
    seen: dict[int, list] = {}
    for workers in (1, 2):
        overrides = [*small, f"protocol.workers={workers}"]
        cfg = compose_config("paper", overrides)
        calls = seen[workers] = []
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cells = run_protocol(
                cfg,
                overrides,
                tmp_path / str(workers),
                on_cell=lambda cell, trained, fresh, calls=calls: calls.append(
                    (cell["env"], cell["sensors"], cell["noise"], fresh, len(trained))
                ),
                progress=False,
            )
        # the cells come back in plan order
        assert [(c["env"], c["sensors"], c["noise"]) for c in cells] == [
            (e, n, s) for e in ("A", "B") for n in (3, 7) for s in (0.01, 0.05)
        ]
    # on_cell sees them in a fixed order (7-sensor pairs start first), each pair's
    # controllers once fresh, whatever the number of workers
    assert seen[1] == seen[2]
    assert [c[:3] for c in seen[1]] == [
        (e, n, s) for n in (7, 3) for e in ("A", "B") for s in (0.01, 0.05)
    ]
    assert [c[3] for c in seen[1]] == [True, False] * 4 and all(c[4] == 2 for c in seen[1])
    one, two = tmp_path / "1", tmp_path / "2"
    assert (one / "tables.json").read_bytes() == (two / "tables.json").read_bytes()
    assert (one / "tables.md").read_bytes() == (two / "tables.md").read_bytes()
    episodes = sorted(str(p.relative_to(one)) for p in one.glob("cells/*/episodes.npz"))
    assert len(episodes) == 8
    assert episodes == sorted(str(p.relative_to(two)) for p in two.glob("cells/*/episodes.npz"))
    for name in episodes:
        with np.load(one / name) as a, np.load(two / name) as b:
            assert a.files == b.files
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])
    figures = {"fig4_episode_A.png", "fig5_time_gap_B.png", "fig6_final_positions_A.png"}
    assert figures | {"fig7_final_positions_B.png"} <= {p.name for p in two.glob("*.png")}


@pytest.mark.parametrize(
    ("stage", "name", "content"),
    [
        ("demonstrate", "summary.json", "{}"),
        ("demonstrate", "summary.json", "[" * 100_000),
        ("train", "metrics.json", '{"controllers": 3, "mean": {}}'),
        ("train", "metrics.json", "\xff"),
        ("paper", "tables.md", "x" * (1 << 17)),
    ],
)
def test_a_reused_runs_result_file_is_read_as_data_from_a_stranger(
    tmp_path: Path, stage: str, name: str, content: str
) -> None:
    """A reused run's files come from the store: a planted one is named, never a traceback."""
    from tmaze.stages import result_text

    (tmp_path / name).write_bytes(content.encode("utf-8", "surrogateescape"))
    text = result_text(stage, tmp_path)
    assert text.startswith(f"{name}: not readable as a {stage} result (") and "\n" not in text


def test_paper_metrics_interval_pools_every_entry_episodes() -> None:
    from tmaze.report import wilson_interval
    from tmaze.stages import paper_metrics

    cells = [
        {"left": 0.5, "right": 1.0, "n_left": 10, "n_right": 10, "neither": 0.0},
        {"left": 0.25, "right": 0.75, "n_left": 4, "n_right": 4, "neither": 0.1},
    ]
    out = paper_metrics(cells, [])
    k, n = 5 + 10 + 1 + 3, 28
    assert (out["success_mean_ci_low"], out["success_mean_ci_high"]) == wilson_interval(k, n)
    assert out["success_mean_ci_low"] < out["success_mean"] < out["success_mean_ci_high"]
