"""The scripted expert: calibration against the paper, dataset shapes, determinism, DART."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.conftest import compose_config
from tmaze.config import DemonstratorConfig, to_object
from tmaze.demonstrator import Demonstrations, ScriptedExpert, collect_demonstrations
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import MazeGeometry

# the paper's expert (section III.A): path length mean and SD [steps]
PAPER_STEPS = {"A": (26.3, 1.6), "B": (34.9, 1.5)}


def demo_cfg(**changes) -> DemonstratorConfig:
    cfg = to_object(compose_config().demonstrator, DemonstratorConfig)
    return dataclasses.replace(cfg, **changes)


@pytest.mark.parametrize("env_name", ["A", "B"])
def test_expert_is_calibrated_to_the_paper(env_name, env_a, env_b, robot7):
    """The issue's calibration figures: mean path within 3 %, its SD within 30 % of the
    paper's, on a seed the calibration did not use."""
    env = env_a if env_name == "A" else env_b
    demos = collect_demonstrations(env, robot7, demo_cfg(n_demos=300), seed=3, progress=False)
    summary = demos.summary(MazeGeometry.from_config(env), env.warmup_steps)
    mean, sd = PAPER_STEPS[env_name]
    assert summary["success_rate"] == 1.0  # failed expert runs are replaced
    assert abs(summary["steps_mean"] - mean) <= 0.03 * mean, summary
    assert abs(summary["steps_sd"] - sd) <= 0.3 * sd, summary
    assert np.isfinite(demos.steps_to_goal).all()
    # the sign is perceived while driving (in all but a rare run whose start jitter showed it
    # only during the warm-up), and lost well before the turn (Figs. 4 and 5)
    assert summary["difficulty.cue_drive_rate"] >= 0.99
    assert summary["difficulty.gap_mean"] >= 5.0


def test_env_b_takes_the_extra_corridor_at_the_experts_speed(env_a, env_b, robot7):
    cfg = demo_cfg(n_demos=300)
    steps = [
        collect_demonstrations(env, robot7, cfg, seed=4, progress=False).steps_to_goal.mean()
        for env in (env_a, env_b)
    ]
    extra = env_b.junction_y - env_a.junction_y
    # 0.4 steps: about 3 standard errors of a difference of two 300-run means
    assert steps[1] - steps[0] == pytest.approx(extra / cfg.cruise_speed, abs=0.4)
    assert steps[1] - steps[0] == pytest.approx(34.9 - 26.3, abs=0.4)


def test_dataset_shapes_ranges_and_free_space(env_a, robot3):
    demos = collect_demonstrations(env_a, robot3, demo_cfg(n_demos=10), seed=0, progress=False)
    T = env_a.warmup_steps + env_a.horizon
    assert demos.inputs.shape == (10, T, 6)
    assert demos.targets.shape == (10, T, 2)
    assert demos.poses.shape == (10, T, 3)
    assert demos.sees_sign.shape == (10, T)
    assert ((demos.inputs >= 0) & (demos.inputs <= 1)).all()
    assert (demos.sign_side == np.tile([0, 1], 5)).all()
    geometry = MazeGeometry.from_config(env_a)
    xy = np.concatenate([demos.poses[..., :2].reshape(-1, 2), demos.final_poses[:, :2]])
    assert geometry.is_free(xy, robot3.radius).all()
    # the robot stands still during the warm-up and the recorded target there is zero
    w = env_a.warmup_steps
    assert np.ptp(demos.poses[:, :w], axis=1).max() == 0.0
    assert (demos.targets[:, :w] == 0).all()
    # each demonstration ends at the goal: commands up to it, none from there on
    for i, steps in enumerate(demos.steps_to_goal.astype(int)):
        assert np.isfinite(demos.targets[i, : w + steps]).all()
        assert np.isnan(demos.targets[i, w + steps :]).all()
    # intended commands stay within the actuator limits
    assert np.nanmax(np.abs(demos.targets[..., 0])) <= robot3.max_turn_deg
    assert np.nanmin(demos.targets[..., 1]) >= robot3.min_speed


def test_full_horizon_demonstrations_stand_still_at_the_goal(env_a, robot7):
    demos = collect_demonstrations(
        env_a, robot7, demo_cfg(n_demos=6, end_at_goal=False), seed=0, progress=False
    )
    w = env_a.warmup_steps
    assert np.isfinite(demos.targets).all()
    for i, steps in enumerate(demos.steps_to_goal.astype(int)):
        assert (demos.targets[i, w + steps :] == 0).all()


def test_failed_expert_runs_are_replaced_by_the_next_of_the_same_side(env_a, robot7):
    # a turn cue far too early makes the sensor-cued expert fail often
    cfg = demo_cfg(n_demos=8, turn_distance=140.0)
    every = collect_demonstrations(
        env_a, robot7, dataclasses.replace(cfg, only_correct=False), seed=2, progress=False
    )
    geometry = MazeGeometry.from_config(env_a)
    assert not every.correct(geometry).all()
    kept = collect_demonstrations(env_a, robot7, cfg, seed=2, progress=False)
    assert kept.correct(geometry).all()
    assert (kept.sign_side == np.tile([0, 1], 4)).all()
    # the correct episodes among the first eight are kept as they were
    first = every.correct(geometry)
    for i in np.flatnonzero(first):
        assert any(np.array_equal(every.inputs[i], k) for k in kept.inputs)


def test_same_seed_same_bytes_other_seed_other_data(env_a, robot7, tmp_path):
    cfg = demo_cfg(n_demos=6)
    a = collect_demonstrations(env_a, robot7, cfg, seed=11, progress=False)
    b = collect_demonstrations(env_a, robot7, cfg, seed=11, progress=False)
    c = collect_demonstrations(env_a, robot7, cfg, seed=12, progress=False)
    a.save(tmp_path / "a.npz")
    b.save(tmp_path / "b.npz")
    loaded_a, loaded_b = (
        Demonstrations.load(tmp_path / "a.npz"),
        Demonstrations.load(tmp_path / "b.npz"),
    )
    for name in Demonstrations.__dataclass_fields__:
        assert getattr(loaded_a, name).tobytes() == getattr(loaded_b, name).tobytes()
    assert not np.array_equal(a.inputs, c.inputs)


def pose_cued(**changes) -> DemonstratorConfig:
    """The expert ``experiment=best`` perturbs: turn and goal judged from the true pose."""
    return demo_cfg(turn_cue="pose", goal_cue="pose", only_correct=False, **changes)


def test_noise_injection_perturbs_execution_but_records_intent(env_a, robot7):
    plain = collect_demonstrations(env_a, robot7, pose_cued(n_demos=8), seed=5, progress=False)
    dart_cfg = pose_cued(n_demos=8, perturb_turn_deg=6.0, perturb_speed=1.0)
    dart = collect_demonstrations(env_a, robot7, dart_cfg, seed=5, progress=False)
    w = env_a.warmup_steps
    # same start and sensors in the warm-up (same streams), different paths afterwards
    assert np.array_equal(plain.poses[:, 0], dart.poses[:, 0])

    def executed_minus_intended_turn(d: Demonstrations) -> float:
        # heading change of a driving step minus the intended turn = executed noise [deg]
        turned = np.diff(d.poses[:, w:, 2], axis=1)
        turned = (turned + 180.0) % 360.0 - 180.0
        residual = turned - d.targets[:, w:-1, 0]
        driving = ~d.collisions[:, w:-1] & np.isfinite(residual)
        return float(residual[driving].std())

    plain_sd, dart_sd = executed_minus_intended_turn(plain), executed_minus_intended_turn(dart)
    assert plain_sd == pytest.approx(robot7.turn_noise_deg, rel=0.15)
    assert dart_sd == pytest.approx(np.hypot(robot7.turn_noise_deg, 6.0), rel=0.15)
    # targets are the expert's intended commands: within limits, not the perturbed ones
    assert np.nanmax(np.abs(dart.targets[..., 0])) <= robot7.max_turn_deg
    assert dart.summary(MazeGeometry.from_config(env_a), w)["success_rate"] >= 0.9


def test_dart_never_turns_beyond_the_actuator_limit_before_noise(env_a, robot7):
    """The executed command (intended + perturbation) is clipped to the robot's limits; only
    the actuator noise comes on top (the paper's robot turns at most 15 deg a step)."""
    quiet = dataclasses.replace(robot7, turn_noise_deg=0.0, speed_noise=0.0)
    cfg = pose_cued(n_demos=40, perturb_turn_deg=30.0, perturb_speed=8.0)
    demos = collect_demonstrations(env_a, quiet, cfg, seed=6, progress=False)
    w = env_a.warmup_steps
    turned = np.diff(np.concatenate([demos.poses, demos.final_poses[:, None]], 1)[..., 2], axis=1)
    turned = (turned + 180.0) % 360.0 - 180.0
    free = ~demos.collisions  # a collision adds its own heading change
    assert np.abs(turned[:, w:][free[:, w:]]).max() <= quiet.max_turn_deg + 1e-9
    assert np.abs(turned[:, w:][free[:, w:]]).max() > 0.99 * quiet.max_turn_deg  # limit reached
    step = np.linalg.norm(np.diff(demos.poses[:, w:, :2], axis=1), axis=-1)
    assert step[free[:, w:-1]].max() <= quiet.max_speed + 1e-9
    # and directly: the simulator clips command + perturbation, then adds the noise
    sim = BatchSim(env_a, robot7)
    sim.reset(np.zeros(3, dtype=np.int64), [np.random.default_rng(i) for i in range(3)])
    command = np.array([[15.0, 17.0], [-15.0, 0.0], [5.0, 10.0]])
    executed = sim.execute(command, np.array([[20.0, 5.0], [-20.0, -5.0], [3.0, 2.0]]))
    noise = np.array([robot7.turn_noise_deg, robot7.speed_noise]) * sim.tape.actuator[:, 0]
    np.testing.assert_allclose(executed - noise, [[15.0, 17.0], [-15.0, 0.0], [8.0, 12.0]])


def test_sensor_cued_turn_comes_from_the_noisy_front_reading(env_a, robot7):
    """The expert turns once its front sensor reads the wall within ``turn_distance``, so the
    turn point varies with the sensor noise; by the true pose it does not."""
    geometry = MazeGeometry.from_config(env_a)

    def turn_y(cfg: DemonstratorConfig) -> np.ndarray:
        demos = collect_demonstrations(env_a, robot7, cfg, seed=9, progress=False)
        expert = ScriptedExpert(geometry, robot7, cfg)
        ys = []
        for i in range(len(demos.sign_side)):
            expert.reset(demos.sign_side[i : i + 1])
            for t in range(env_a.warmup_steps, demos.inputs.shape[1]):
                expert.perceive(demos.poses[i, t : t + 1], demos.inputs[i, t : t + 1])
                if expert.turning[0]:
                    ys.append(demos.poses[i, t, 1])
                    break
        return np.array(ys)

    sensed = turn_y(demo_cfg(n_demos=60))
    posed = turn_y(demo_cfg(n_demos=60, turn_cue="pose"))
    far_wall = env_a.junction_y + env_a.arm_width
    assert (posed >= far_wall - 100.0).all() and posed.std() < 17.0
    assert sensed.std() > posed.std()
    assert abs(np.median(sensed) - np.median(posed)) < 17.0  # the same rule, on average
