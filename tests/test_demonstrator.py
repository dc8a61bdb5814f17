"""The scripted expert: calibration against the paper, dataset shapes, determinism, DART."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.conftest import compose_config
from tmaze.config import DemonstratorConfig, to_object
from tmaze.demonstrator import Demonstrations, collect_demonstrations
from tmaze.sim.geometry import MazeGeometry

PAPER_STEPS = {"A": 26.3, "B": 34.9}


def demo_cfg(**changes) -> DemonstratorConfig:
    cfg = to_object(compose_config().demonstrator, DemonstratorConfig)
    return dataclasses.replace(cfg, **changes)


@pytest.mark.parametrize("env_name", ["A", "B"])
def test_expert_is_calibrated_to_the_paper(env_name, env_a, env_b, robot7):
    env = env_a if env_name == "A" else env_b
    demos = collect_demonstrations(env, robot7, demo_cfg(n_demos=100), seed=3, progress=False)
    summary = demos.summary(MazeGeometry.from_config(env))
    assert summary["success_rate"] == 1.0
    assert abs(summary["steps_mean"] - PAPER_STEPS[env_name]) <= 0.1 * PAPER_STEPS[env_name]
    assert np.isfinite(demos.steps_to_goal).all()


def test_dataset_shapes_ranges_and_free_space(env_a, robot3):
    demos = collect_demonstrations(env_a, robot3, demo_cfg(n_demos=10), seed=0, progress=False)
    T = env_a.warmup_steps + env_a.horizon
    assert demos.inputs.shape == (10, T, 6)
    assert demos.targets.shape == (10, T, 2)
    assert demos.poses.shape == (10, T, 3)
    assert ((demos.inputs >= 0) & (demos.inputs <= 1)).all()
    assert (demos.sign_side == np.tile([0, 1], 5)).all()
    geometry = MazeGeometry.from_config(env_a)
    xy = np.concatenate([demos.poses[..., :2].reshape(-1, 2), demos.final_poses[:, :2]])
    assert geometry.is_free(xy, robot3.radius).all()
    # the robot stands still during the warm-up and the recorded target there is zero
    w = env_a.warmup_steps
    assert np.ptp(demos.poses[:, :w], axis=1).max() == 0.0
    assert (demos.targets[:, :w] == 0).all()
    # intended commands stay within the actuator limits
    assert np.abs(demos.targets[..., 0]).max() <= robot3.max_turn_deg
    assert demos.targets[..., 1].min() >= robot3.min_speed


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
    for name in ("inputs", "targets", "poses", "final_poses", "steps_to_goal"):
        assert getattr(loaded_a, name).tobytes() == getattr(loaded_b, name).tobytes()
    assert not np.array_equal(a.inputs, c.inputs)


def test_noise_injection_perturbs_execution_but_records_intent(env_a, robot7):
    plain = collect_demonstrations(env_a, robot7, demo_cfg(n_demos=8), seed=5, progress=False)
    dart_cfg = demo_cfg(n_demos=8, perturb_turn_deg=6.0, perturb_speed=1.0)
    dart = collect_demonstrations(env_a, robot7, dart_cfg, seed=5, progress=False)
    w = env_a.warmup_steps
    # same start and sensors in the warm-up (same streams), different paths afterwards
    assert np.array_equal(plain.poses[:, 0], dart.poses[:, 0])

    def executed_minus_intended_turn(d: Demonstrations) -> float:
        # heading change of a driving step minus the intended turn = executed noise [deg]
        turned = np.diff(d.poses[:, w:, 2], axis=1)
        turned = (turned + 180.0) % 360.0 - 180.0
        residual = turned - d.targets[:, w:-1, 0]
        no_collision = ~d.collisions[:, w:-1]
        return float(residual[no_collision].std())

    plain_sd, dart_sd = executed_minus_intended_turn(plain), executed_minus_intended_turn(dart)
    assert plain_sd == pytest.approx(robot7.turn_noise_deg, rel=0.15)
    assert dart_sd == pytest.approx(np.hypot(robot7.turn_noise_deg, 6.0), rel=0.15)
    # targets are the expert's intended commands: within limits, not the perturbed ones
    assert np.abs(dart.targets[..., 0]).max() <= robot7.max_turn_deg
    assert dart.summary(MazeGeometry.from_config(env_a))["success_rate"] >= 0.9
