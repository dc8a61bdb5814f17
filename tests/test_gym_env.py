"""The single-robot gymnasium view: API conformance, seeding, episode end and reward."""

from __future__ import annotations

import subprocess
import sys
import warnings
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import OUTCOME_NAMES
from tmaze.sim.gym_env import ENV_ID, TMazeEnv

# check_env's advice to normalise the action box to [-1, 1]: the actions are the paper's
# physical units on purpose (wrap with gymnasium.wrappers.RescaleAction to get [-1, 1])
_ALLOWED_WARNING = "symmetric and normalized space"


def run(env: TMazeEnv, seed: int | None, actions: np.ndarray, options: dict | None = None):
    """Observations, rewards, flags and infos of one episode under fixed actions."""
    obs, info = env.reset(seed=seed, options=options)
    out = {"obs": [obs], "rew": [], "term": [], "trunc": [], "info": [info]}
    for a in actions:
        obs, rew, term, trunc, info = env.step(a)
        for key, value in zip(out, (obs, rew, term, trunc, info), strict=True):
            out[key].append(value)
        if term or trunc:
            break
    return out


@pytest.mark.parametrize(("env_name", "robot_name"), [("A", "sensors7"), ("B", "sensors3")])
def test_check_env_passes(env_name: str, robot_name: str) -> None:
    env = gymnasium.make(ENV_ID, env_name=env_name, robot_name=robot_name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the unwrapped env with its registry spec: check_env also tests render modes then
        check_env(env.unwrapped)
    flagged = [str(w.message) for w in caught if _ALLOWED_WARNING not in str(w.message)]
    assert flagged == []


def test_spaces_follow_the_robot_config(robot3) -> None:
    env = TMazeEnv.from_names("B", "sensors3")
    assert env.observation_space.shape == (6,) and env.observation_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.low, [-robot3.max_turn_deg, robot3.min_speed])
    np.testing.assert_array_equal(env.action_space.high, [robot3.max_turn_deg, robot3.max_speed])
    assert env.max_episode_steps == env.env_config.warmup_steps + env.env_config.horizon == 66


def test_same_seed_same_episode_different_seed_different(env_a, robot7) -> None:
    actions = np.random.default_rng(0).uniform([-15, 0], [15, 17], (100, 2))
    a = run(TMazeEnv(env_a, robot7), 42, actions)
    b = run(TMazeEnv(env_a, robot7), 42, actions)
    c = run(TMazeEnv(env_a, robot7), 43, actions)
    np.testing.assert_array_equal(np.array(a["obs"]), np.array(b["obs"]))
    assert a["rew"] == b["rew"]
    poses = [np.array([i["pose"] for i in r["info"]]) for r in (a, b, c)]
    np.testing.assert_array_equal(poses[0], poses[1])
    assert not np.allclose(poses[0], poses[2])


def test_reset_without_seed_continues_the_stream(env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7)
    first, _ = env.reset(seed=1)
    second, _ = env.reset()
    assert not np.array_equal(first, second)  # a new episode, not a replay
    again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(first, again)


def test_episode_runs_to_truncation_and_never_terminates(env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7)
    out = run(env, 0, np.tile([0.0, 17.0], (200, 1)))
    n = env_a.warmup_steps + env_a.horizon
    assert len(out["rew"]) == n
    assert out["trunc"] == [False] * (n - 1) + [True]
    assert not any(out["term"])
    last = out["info"][-1]
    assert last["t"] == n
    # the outcome is the arm the final pose lies in, rewarded only if it is the sign's side
    arm = env.sim.geometry.classify(last["pose"][None, :2])[0]
    assert last["outcome"] == OUTCOME_NAMES[arm]
    assert out["rew"] == [0.0] * (n - 1) + [float(arm == last["sign_side"])]
    assert any(i["collided"] for i in out["info"][1:])  # it hit the top wall and went on
    with pytest.raises(RuntimeError):
        env.step(np.zeros(2))


def steer_to_arm(info: dict, arm: int, env_cfg) -> np.ndarray:
    """Privileged pose controller: up the corridor's centre, then into arm 0 (left) / 1."""
    x, y, heading = info["pose"]
    arm_y = env_cfg.junction_y + 0.5 * env_cfg.arm_width
    centre_x = 0.5 * (env_cfg.corridor_left_x + env_cfg.corridor_right_x)
    if y < arm_y - 40.0:
        target = 90.0 + np.clip(0.5 * (centre_x - x), -30, 30)
    else:
        target = 180.0 if arm == 0 else 0.0
    err = (target - heading + 180.0) % 360.0 - 180.0
    return np.array([np.clip(err, -15, 15), 17.0 if abs(err) < 30 else 8.0])


@pytest.mark.parametrize("sign_side", [0, 1])
def test_reward_is_one_exactly_in_the_signalled_arm(sign_side: int, env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7)
    for arm, expected in ((sign_side, 1.0), (1 - sign_side, 0.0)):
        _, info = env.reset(seed=3, options={"sign_side": sign_side})
        assert info["sign_side"] == sign_side
        rewards, done = [], False
        while not done:
            _, rew, term, trunc, info = env.step(steer_to_arm(info, arm, env_a))
            rewards.append(rew)
            done = term or trunc
        assert info["outcome"] == ("left", "right")[arm]
        assert sum(rewards) == rewards[-1] == expected
        assert info["is_success"] == (expected == 1.0)


def test_sign_side_option_keeps_the_noise_stream(env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7)
    _, free = env.reset(seed=5)
    forced = 1 - free["sign_side"]
    _, info = env.reset(seed=5, options={"sign_side": forced})
    assert info["sign_side"] == forced
    np.testing.assert_array_equal(info["pose"], free["pose"])  # same start jitter
    with pytest.raises(ValueError, match="sign_side"):
        env.reset(seed=5, options={"sign_side": 2})


def test_sign_side_is_drawn_from_the_seed(env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7)
    sides = [env.reset(seed=s)[1]["sign_side"] for s in range(40)]
    assert 10 < sum(sides) < 30
    assert sides == [env.reset(seed=s)[1]["sign_side"] for s in range(40)]


def test_gym_env_is_a_view_of_batch_sim(env_b, robot3) -> None:
    noisy = replace(robot3, sensor_noise=0.2)
    env = TMazeEnv(env_b, noisy, sensor_noise=0.01)
    _, info = env.reset(seed=9)
    sim = env.sim
    assert isinstance(sim, BatchSim) and sim.batch_size == 1 and sim.sensor_noise == 0.01
    np.testing.assert_array_equal(sim.poses[0], info["pose"])
    # a NaN action is a zero action, as in the batch simulator
    for _ in range(env_b.warmup_steps):
        env.step(np.zeros(2))
    before = sim.poses[0].copy()
    env.step(np.array([np.nan, np.nan]))
    assert np.linalg.norm(sim.poses[0, :2] - before[:2]) < 3.0  # only actuator noise moved it


def test_import_tmaze_registers_the_env_without_importing_the_simulator() -> None:
    code = (
        "import sys, gymnasium, tmaze\n"
        "assert 'tmaze.sim' not in sys.modules, 'the simulator was imported'\n"
        "env = gymnasium.make('tmaze/TMaze-v0', env_name='B', robot_name='sensors3')\n"
        "assert env.observation_space.shape == (6,)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_rgb_array_frames_show_the_maze_the_sign_and_the_robot(env_a, robot7) -> None:
    env = gymnasium.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0, options={"sign_side": 1})
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3

    def red(frame: np.ndarray) -> np.ndarray:
        return (frame[..., 0] > 200) & (frame[..., 1] < 80) & (frame[..., 2] < 80)

    # the light sign is off during the stand-still: nothing red in the warm-up's frames
    assert not red(first).any()
    dark = (first < 40).all(axis=-1)
    rows = np.flatnonzero(dark.any(axis=1))
    for _ in range(env_a.warmup_steps):
        env.step(np.array([0.0, robot7.max_speed]))
    lit = red(env.render())  # the first driving step: the sign is lit, on the right wall
    assert lit[:, lit.shape[1] // 2 :].sum() > 0 and lit[:, : lit.shape[1] // 2].sum() == 0
    for _ in range(5):
        env.step(np.array([0.0, robot7.max_speed]))
    later = (env.render() < 40).all(axis=-1)
    assert np.flatnonzero(later.any(axis=1)).mean() < rows.mean()  # the robot drove up
    with pytest.raises(ValueError, match="render_mode"):
        TMazeEnv(env_a, robot7, render_mode="human")
    assert TMazeEnv(env_a, robot7).render() is None
