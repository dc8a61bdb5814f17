"""The config fuzz (``benchmarks/fuzz_config.py``, issue 12): every bad value is rejected up
front with one line, or gives a sensible result; never a traceback, a hang or nonsense
(geometry that does not fit the robot included: the env and robot checks refuse it, and a
maze the scripted expert cannot solve stops its demonstrations with one line).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from benchmarks.fuzz_config import (
    Case,
    counts,
    fuzz_cases,
    run_in_process,
    run_subprocess,
    schema_leaves,
)
from tests.conftest import compose_config
from tmaze.config import ConfigError, validate


def assert_clean(outcomes) -> None:
    bad = [o for o in outcomes if o.kind in ("traceback", "hang", "nonsense")]
    assert not bad, [(o.override, o.kind, o.detail) for o in bad]


def test_the_issues_named_inputs_in_process() -> None:
    outcomes = run_in_process(fuzz_cases(quick=True), timeout_s=60)
    assert_clean(outcomes)
    kinds = {o.override: o.kind for o in outcomes}
    for override in (
        "env.corridor_scale=inf",
        "model.nodes.reservoir.units=abc",
        "model.nodes.reservoir._target_=builtins.open",
        "robot.n_sensors=10000",
        "env.horizon=1000000",
        "protocol.reservoirs=100000",
        "model.nodes.reservoir.units=10000000",
        "study=../../../x",
        "env.name=X",
        "inputs.demos=demos.npz",
    ):
        assert kinds[override] == "rejected", override
    assert not Path("/tmp/tmaze_fuzz.pth").exists()


def _fast_override(base, key: str, text: str):
    """``key=text`` applied as Hydra's override parser reads it, on a copy of ``base``."""
    value = OverridesParser.create().parse_override(f"{key}={text}").value()
    cfg = copy.deepcopy(base)
    OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def test_every_leaf_rejects_non_finite_and_wrong_typed_values() -> None:
    base = compose_config("paper")
    tried = 0
    for key, default in schema_leaves(base):
        texts = ["abc", "''", "[]"]
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            texts += ["nan", "inf", "-inf"]
        for text in texts:
            tried += 1
            try:
                cfg = _fast_override(base, key, text)
            except OmegaConfBaseException:
                continue  # the schema's type refuses it at composition
            try:
                validate(cfg)
            except ConfigError as err:
                assert "\n" not in str(err)
                continue
            value = OmegaConf.select(cfg, key)
            # accepted: only a string leaf may take a string, and nothing non-finite passes
            assert not (isinstance(value, float) and not math.isfinite(value)), (key, text)
            assert isinstance(value, str) or text == "[]", (key, text, value)
    assert tried > 300


@pytest.mark.slow
def test_every_leaf_in_process() -> None:
    outcomes = run_in_process(fuzz_cases(), timeout_s=90)
    assert len(outcomes) > 800
    assert_clean(outcomes)
    assert counts(outcomes)["rejected"] > 0.7 * len(outcomes)


@pytest.mark.slow
def test_the_issues_named_inputs_as_stage_processes(tmp_path: Path) -> None:
    cases = [c for c in fuzz_cases(quick=True)]
    cases += [Case("paper", "protocol.sensors=[3]"), Case("paper", "seed=3")]
    outcomes = [run_subprocess(c, tmp_path / f"run{i}", timeout_s=300) for i, c in enumerate(cases)]
    assert_clean(outcomes)
    assert counts(outcomes)["sensible"] >= 2
