"""Every config group composes and validates; bad values fail early with one clear line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import CONF_DIR, compose_config
from tmaze.config import ConfigError, validate

STAGES = ("demonstrate", "train", "evaluate", "paper")
GROUPS = {
    group: sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))
    for group in (
        "env",
        "robot",
        "demonstrator",
        "model",
        "trainer",
        "evaluator",
        "protocol",
        "tracking",
    )
}


@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_composes_on_defaults(stage):
    cfg = compose_config(stage)
    validate(cfg)
    assert cfg.stage == stage


@pytest.mark.parametrize(
    "override", [f"{g}={o}" for g, options in GROUPS.items() for o in options], ids=str
)
def test_every_group_option_composes_and_validates(override):
    validate(compose_config("paper", [override]))


@pytest.mark.parametrize(
    "experiment", sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
)
def test_every_experiment_composes(experiment):
    cfg = compose_config("paper", [f"experiment={experiment}"])
    validate(cfg)
    assert cfg.experiment == experiment


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("robot.n_sensors=0", "robot.n_sensors"),
        ("robot.sensor_noise=-0.1", "robot.sensor_noise"),
        ("robot.max_speed=-1", "robot.max_speed"),
        ("env.horizon=0", "env.horizon"),
        ("env.corridor_scale=0", "env.corridor_scale"),
        ("env.sign_lit_from=sometimes", "env.sign_lit_from"),
        ("evaluator.engine=gpu", "evaluator.engine"),
        ("evaluator.sensor_noise=-1", "evaluator.sensor_noise"),
        ("protocol.runs_per_reservoir=7", "protocol.runs_per_reservoir"),
        ("demonstrator.n_demos=1", "demonstrator.n_demos"),
        ("demonstrator.turn_cue=compass", "demonstrator.turn_cue"),
        ("protocol.split=train", "protocol.split"),
        # the sign must be a stretch of the main corridor's wall, of non-zero length
        ("env.sign_y_min=60 env.sign_y_max=60", "env.sign_y_min/sign_y_max"),
        ("env.sign_y_min=-5", "env.sign_y_min/sign_y_max"),
        ("env.sign_y_max=1000", "env.sign_y_min/sign_y_max"),
        ("env.sign_y_max=146 env.corridor_length=146", "env.sign_y_min/sign_y_max"),
        # every start pose the jitter allows must be free space for the robot's body
        ("env.start_x=250", "env.start_x/start_y"),
        ("env.start_y=5", "env.start_x/start_y"),
        ("env.start_x=305", "env.start_x/start_y"),
        ("env.start_jitter_xy=45", "env.start_x/start_y"),
        ("robot.radius=25", "env.start_x/start_y"),
        # the robot must fit the corridor and the arms; the goal must lie inside the arm
        ("env.arm_width=15", "env.arm_width"),
        (
            "env.corridor_right_x=318 env.start_x=309 env.start_jitter_xy=0",
            "env.corridor_right_x",
        ),
        ("env.goal_depth=300", "env.goal_depth"),
        ("robot.n_sensors=4", "demonstrator.turn_cue"),
    ],
)
def test_bad_values_name_the_key_and_what_is_allowed(override, key):
    with pytest.raises(ConfigError) as err:
        validate(compose_config("paper", override.split()))
    assert str(err.value).startswith(f"{key}:")
    assert "allowed:" in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "override",
    [
        "env.goal_depth=0",  # a goal on the arm's end wall: unreachable for the robot's body
        "env.start_heading_deg=0",  # facing a side wall, the front sensor reads "the T" at once
        "robot.max_turn_deg=1.9",  # cannot make the turn
    ],
)
def test_a_maze_the_expert_cannot_solve_is_refused_before_any_work(override):
    with pytest.raises(ConfigError, match=r"^env: a maze in which the scripted expert reached"):
        validate(compose_config("demonstrate", [override]))
    validate(compose_config("demonstrate", []))  # the shipped world passes the same probe


def test_a_mistyped_value_fails_at_composition():
    with pytest.raises(Exception, match="n_sensors"):
        compose_config("paper", ["robot.n_sensors=seven"])


def demonstrate(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """Run the demonstrate stage as a user would, from ``cwd``."""
    return subprocess.run(
        [sys.executable, "-m", "pipelines.demonstrate", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("robot.n_sensors=0", "robot.n_sensors: got 0; allowed: an int >= 1"),
        ("env=C", "env: no config 'env/C'; allowed: A, B, long"),
        ("robot.n_sensors=seven", "robot.n_sensors: Value 'seven' of type 'str' could not"),
        ("experiment=1", "experiment: got 1; allowed: null or one of best, paper"),
        ("env.sign_y_max=1000", "env.sign_y_min/sign_y_max: got"),
        ("env.arm_width=15", "env.arm_width: got 15.0; allowed: > the robot's"),
        # a node the train stage cannot train is named for what it is, not as a graph error
        (
            "model.nodes.reservoir._target_=reservoirpy.nodes.LocalPlasticityReservoir",
            "model.nodes.reservoir._target_: LocalPlasticityReservoir is trained unsupervised, "
            "and the readout's features behind an unsupervised node are collected on the "
            "batched engine only, where it cannot run (type LocalPlasticityReservoir",
        ),
        # a misspelt class offers the closest ones
        (
            "model.nodes.reservoir._target_=reservoirpy.nodes.Reservor",
            "model.nodes.reservoir._target_: 'reservoirpy.nodes.Reservor' is nothing, not a "
            "Node class (closest: reservoirpy.nodes.Reservoir,",
        ),
        # a key added without '+': the keys there are, and Hydra's own hint
        (
            "model.nodes.reservoir.foo=1",
            "model.nodes.reservoir.foo: Key 'foo' is not in struct; allowed: a key "
            "model.nodes.reservoir has (_target_, units, sr, lr, input_scaling, "
            "input_connectivity, rc_connectivity), or a new key added with '+' "
            "(Hydra: To append to your config use +model.nodes.reservoir.foo=1)",
        ),
    ],
)
def test_bad_override_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, override, expect):
    run_dir = tmp_path / "run"
    proc = demonstrate(tmp_path, override, f"hydra.run.dir={run_dir}")
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"config error: {expect}"), lines
    assert not run_dir.exists()
    assert not (tmp_path / "mlruns").exists()


@pytest.mark.slow
def test_a_bad_job_in_a_multirun_refuses_the_sweep_before_any_job(tmp_path: Path):
    sweep_dir = tmp_path / "sweep"
    proc = demonstrate(
        tmp_path,
        "-m",
        "robot.n_sensors=0,3",
        "debug=quick",
        "tracking=off",
        f"hydra.sweep.dir={sweep_dir}",
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert lines[0] == (
        "config error: job 0 (robot.n_sensors=0): robot.n_sensors: got 0; allowed: an int >= 1"
    )
    assert lines[1].startswith("config error: multirun refused: 1 of 2 jobs fail their checks")
    assert len(lines) == 2
    assert not sweep_dir.exists()  # no job ran, no sweep folder was made


@pytest.mark.parametrize("stage", STAGES)
def test_world_standstill_is_one_override_of_every_stage(stage):
    """``world=standstill`` restores the world before issue 17 in every stage: the sign lit
    during the warm-up, where that calibration put it, with its collision rule."""
    driving = compose_config(stage, [])
    standstill = compose_config(stage, ["world=standstill", "env=B", "robot=sensors3"])
    validate(standstill)
    assert driving.env.sign_lit_from == "drive"
    assert standstill.env.sign_lit_from == "start"
    assert (standstill.env.sign_y_min, standstill.env.sign_y_max) == (30.0, 50.0)
    assert (standstill.robot.collision_step_back, standstill.robot.collision_turn_deg) == (
        10.0,
        10.0,
    )
    # the world changes only the cue and the collision rule, never the chosen env or robot
    assert (standstill.env.name, standstill.robot.n_sensors) == ("B", 3)
    assert standstill.env.corridor_scale == compose_config(stage, ["env=B"]).env.corridor_scale
