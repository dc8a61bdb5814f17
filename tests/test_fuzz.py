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


# --- the kinds beyond one leaf (issue 19, item 7) -------------------------------------------

IN_PROCESS_FAMILIES = ("model_file", "prefix", "interpolation", "name", "combined")


def _family(name: str, n_combined: int = 0):
    from benchmarks.fuzz_config import extended_cases

    return [c for c in extended_cases(n_combined=n_combined) if c.family == name]


@pytest.mark.parametrize("family", IN_PROCESS_FAMILIES)
def test_each_extended_kind_is_rejected_or_sensible_in_process(family: str) -> None:
    outcomes = run_in_process(_family(family), timeout_s=90)
    assert len(outcomes) >= 10
    assert_clean(outcomes)
    kinds = {o.kind for o in outcomes}
    assert "rejected" in kinds  # every family holds inputs that must be refused


def test_a_users_bad_model_file_is_one_line_naming_its_file_and_line() -> None:
    from benchmarks.fuzz_config import MODEL_FILE_EDITS

    by_edit = dict(zip([n for n, _ in MODEL_FILE_EDITS], _family("model_file"), strict=True))
    for edit in ("a tab", "a duplicate key", "a python tag", "an unclosed bracket"):
        (outcome,) = run_in_process([by_edit[edit]], timeout_s=60)
        assert outcome.kind == "rejected", (edit, outcome.detail)
        assert "mine.yaml line " in outcome.detail, (edit, outcome.detail)
    for edit in ("a copy", "30 units"):
        (outcome,) = run_in_process([by_edit[edit]], timeout_s=90)
        assert outcome.kind == "sensible", (edit, outcome.detail)


@pytest.mark.slow
def test_random_pairs_of_in_range_values_are_rejected_or_sensible() -> None:
    outcomes = run_in_process(_family("combined", n_combined=40)[-40:], timeout_s=90)
    assert len(outcomes) == 40
    assert_clean(outcomes)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["hydra", "uri", "model_file"])
def test_each_extended_kind_as_stage_processes(tmp_path: Path, family: str) -> None:
    """Hydra's settings and the tracking store act only in a real stage process: each is
    one line before any folder or store is made, or a run whose outputs pass the oracle."""
    cases = _family(family)
    outcomes = [
        run_subprocess(c, tmp_path / f"case{i}" / "run", timeout_s=300) for i, c in enumerate(cases)
    ]
    assert_clean(outcomes)
    assert {"rejected"} <= {o.kind for o in outcomes}
    assert not Path("/tmp/tmaze_fuzz_subdir").exists()
