"""The delay study (docs/delay.md): the horizon that follows the corridor, and the pure parts
of ``experiments.delay_study`` (selection on validation episodes only, intervals, errors)."""

from __future__ import annotations

import math

import pytest

from tests.conftest import compose_config
from tmaze.config import ConfigError, corridor_horizon, validate


@pytest.mark.parametrize(
    ("scale", "horizon"), [(1, 38), (2, 49), (3, 59), (5, 80), (7, 100), (10, 131)]
)
def test_long_horizon_follows_the_corridor(scale: int, horizon: int) -> None:
    cfg = compose_config("paper", ["env=long", f"env.corridor_scale={scale}"])
    validate(cfg)
    assert cfg.env.horizon == horizon
    # the rule: A's 38 steps plus the extra corridor at cruise speed, with 20 % slack
    assert horizon == math.ceil(38 + 1.2 * 146 * (scale - 1) / 17)


def test_an_explicit_horizon_wins_and_a_and_b_keep_the_papers() -> None:
    assert compose_config("paper", ["env=long", "env.horizon=80"]).env.horizon == 80
    assert compose_config("paper", ["env=A"]).env.horizon == 38
    assert compose_config("paper", ["env=B"]).env.horizon == 46


def test_a_shrunk_corridor_is_one_line() -> None:
    with pytest.raises(ConfigError) as err:
        validate(compose_config("paper", ["env=long", "env.corridor_scale=0.5"]))
    text = str(err.value)
    assert "\n" not in text and "env.corridor_scale" in text
    with pytest.raises(ConfigError, match="slack"):
        corridor_horizon(38, 2.0, 146.0, 17.0, 0.5)


# --------------------------------------------------------------------------------------------
# experiments.delay_study: the pure parts


def _cell(noise: float, left: float, right: float, n: int = 150, gap: float = 30.0) -> dict:
    return {
        "env": "long",
        "sensors": 7,
        "noise": noise,
        "left": left,
        "right": right,
        "n_left": n,
        "n_right": n,
        "neither": 0.0,
        "difficulty": {"gap_mean": gap, "gap_sd": 2.0, "collision_before_goal_rate": 0.1},
        "demos": {"difficulty.gap_mean": gap - 1.0},
    }


def _job(row, scale, candidate, split, seed, success, start=0, run_id="r"):
    from experiments.delay_study import Job

    cells = {n: _cell(n, success, success) for n in (0.01, 0.05)}
    return Job(row, scale, candidate, split, seed, run_id, start, cells, {"env.horizon": "80"})


LR = "model.nodes.reservoir.lr"


def test_choice_is_made_on_validation_episodes_only() -> None:
    """Two candidates whose validation and test scores rank them oppositely: the choice and
    the reported entry are the validation winner's, and a test job given to the chooser is
    refused rather than used."""
    from experiments.delay_study import DelayStudyError, choose, report_entries

    a, b = ((LR, "0.1"),), ((LR, "0.2"),)
    validation = [
        _job("leak", 5.0, a, "validation", 1000, 0.80),
        _job("leak", 5.0, a, "validation", 1001, 0.70),  # seeds pooled: 0.75
        _job("leak", 5.0, b, "validation", 1000, 0.72),
    ]
    test = [
        _job("leak", 5.0, a, "test", 0, 0.60, run_id="test-a"),
        _job("leak", 5.0, b, "test", 0, 0.95, run_id="test-b"),
    ]
    chosen = choose(validation)
    assert chosen[("leak", 5.0)]["candidate"] == a
    assert chosen[("leak", 5.0)]["score"] == pytest.approx(0.75)
    entries, missing = report_entries(test, chosen)
    assert {e["run_id"] for e in entries} == {"test-a"} and not missing
    assert [e["success"] for e in entries] == [pytest.approx(0.60)] * 2
    with pytest.raises(DelayStudyError, match="validation episodes"):
        choose(validation + test)
    with pytest.raises(DelayStudyError, match="calibration seed"):
        choose([_job("leak", 5.0, a, "validation", 0, 0.9)])  # a reported seed


def test_the_newest_test_run_of_a_choice_is_reported_and_a_missing_one_named() -> None:
    from experiments.delay_study import choose, report_entries

    a = ((LR, "0.1"),)
    chosen = choose([_job("leak", s, a, "validation", 1000, 0.8) for s in (3.0, 5.0)])
    test = [
        _job("leak", 3.0, a, "test", 0, 0.5, start=1, run_id="old"),
        _job("leak", 3.0, a, "test", 0, 0.7, start=2, run_id="new"),
    ]
    entries, missing = report_entries(test, chosen)
    assert {e["run_id"] for e in entries} == {"new"}
    assert missing == [("leak", 5.0, "lr=0.1")]


def test_success_is_the_mean_of_left_and_right_with_the_pooled_wilson_interval() -> None:
    from experiments.delay_study import DelayStudyError, success_interval
    from tmaze.report import wilson_interval

    mean, low, high = success_interval(_cell(0.01, 0.9, 0.8))
    assert mean == pytest.approx(0.85)
    assert (low, high) == pytest.approx(wilson_interval(255, 300))
    assert low < mean < high
    lopsided = _cell(0.01, 0.9, 0.8) | {"n_right": 140}
    with pytest.raises(DelayStudyError, match="balanced"):
        success_interval(lopsided)


def test_targets_need_the_intervals_apart() -> None:
    from experiments.delay_study import check_targets, report_entry

    entries = [
        report_entry(_job(row, 5.0, (), "test", 0, s), 0.01)
        for row, s in (("adaptive", 0.92), ("leak", 0.88))
    ]
    holds = {t["target"]: t["holds"] for t in check_targets(entries)}
    assert holds["adaptive_esn at 5x >= 0.90"] is True
    assert holds["adaptive_esn at 10x >= 0.80"] is None  # not run
    # 0.92 vs 0.88 over 300 runs each: the 95 % intervals overlap
    assert holds["adaptive_esn above the best fixed leak at 5x beyond the 95 % intervals"] is False


def test_test_commands_group_corridors_by_choice() -> None:
    from experiments.delay_study import choose, rerun_commands, with_fixed_rows

    a, b = ((LR, "0.1"),), ((LR, "0.2"),)
    jobs = [
        _job("leak", 3.0, a, "validation", 1000, 0.9),
        _job("leak", 3.0, b, "validation", 1000, 0.8),
        _job("leak", 5.0, a, "validation", 1000, 0.9),
        _job("leak", 10.0, b, "validation", 1000, 0.9),
    ]
    esn = [_job("esn", 1.0, (), "test", 0, 0.9)]
    commands = rerun_commands(with_fixed_rows(choose(jobs), esn))
    assert any(
        "sweep=delay_study_esn" in c and "env.corridor_scale=1 " in c + " " for c in commands
    )
    assert any("env.corridor_scale=3,5 model.nodes.reservoir.lr=0.1" in c for c in commands)
    assert any("env.corridor_scale=10 model.nodes.reservoir.lr=0.2" in c for c in commands)
    assert all("protocol.split=test seed=0 protocol.reservoirs=10" in c for c in commands)


def test_a_bad_parent_is_one_line(monkeypatch, capsys) -> None:
    import mlflow.tracking

    import experiments.delay_study as study

    class Store:
        experiment_id = "1"

    class Client:
        def search_runs(self, *args, **kwargs):
            return []

        def get_run(self, run_id):
            raise RuntimeError(f"Run '{run_id}' not found\nwith a long trace")

    monkeypatch.setattr(study, "open_store", lambda overrides: Store())
    monkeypatch.setattr(mlflow.tracking, "MlflowClient", Client)
    for ref in ("nope", "0" * 32):
        with pytest.raises(SystemExit) as code:
            study.main(["report", "--parent", ref])
        assert code.value.code == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and err.startswith("delay study error: --parent " + ref)


def test_the_figure_is_written(tmp_path) -> None:
    from experiments.delay_study import plot_study, report_entry

    entries = [
        report_entry(_job(row, s, (), "test", 0, 1.0 if s == 1.0 else 0.7), n)
        for row in ("esn", "leak", "adaptive", "ip")
        for s in (1.0, 5.0)
        for n in (0.01, 0.05)
    ]
    path = plot_study(entries, tmp_path / "delay.png")
    assert path.stat().st_size > 10_000


def test_a_choice_among_fewer_candidates_is_named() -> None:
    from experiments.delay_study import choose, incomplete

    a, b = ((LR, "0.1"),), ((LR, "0.2"),)
    jobs = [_job("leak", 3.0, c, "validation", 1000, 0.9) for c in (a, b)]
    jobs.append(_job("leak", 5.0, a, "validation", 1000, 0.9))
    assert incomplete(choose(jobs)) == ["incomplete: leak at 5x chosen among 1 of 2 candidates"]


@pytest.mark.parametrize("row", ["esn", "leak", "adaptive", "ip"])
def test_each_rows_sweep_runs_one_pair_of_the_long_world(row: str) -> None:
    """A job of a row's sweep is one (env, sensors) pair -- the stretched world, 7 sensors,
    both test noises -- not the paper's grid, with the row's model and its horizon rule."""
    from experiments.delay_study import ROWS
    from tmaze.stages import protocol_plan

    overrides = [f"sweep=delay_study_{row}", "env.corridor_scale=5", "seed=1000"]
    cfg = compose_config("paper", overrides)
    validate(cfg)
    (plan,) = protocol_plan(cfg, overrides)
    assert (plan.env, plan.sensors, plan.noises) == ("long", 7, (0.01, 0.05))
    assert cfg.model.name == next(r.model for r in ROWS if r.name == row)
    assert cfg.env.horizon == 80 and cfg.protocol.split == "validation"
