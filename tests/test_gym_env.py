"""The single-robot gymnasium view: API conformance, seeding, episode end and reward, the
registration's TimeLimit, and the render modes (frames, the human window)."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import tmaze
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import OUTCOME_NAMES
from tmaze.sim.gym_env import DEFAULT_EPISODE_STEPS, ENV_ID, TMazeEnv
from tmaze.sim.render import COLOURS, FrameRenderer, human_render_error, ray_hits
from tmaze.sim.sensors import read_sensors

# check_env's advice to normalise the action box to [-1, 1]: the actions are the paper's
# physical units on purpose (wrap with gymnasium.wrappers.RescaleAction to get [-1, 1])
_ALLOWED_WARNING = "symmetric and normalized space"
# check_env on the env gymnasium.make returns (TimeLimit and the other wrappers) says so
_WRAPPED_WARNING = "different from the unwrapped version"

# the render modes that can run on this machine: human needs a display (tested apart)
RUNNABLE_RENDER_MODES = [
    m for m in TMazeEnv.metadata["render_modes"] if m != "human" or human_render_error() is None
]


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


def check_env_here(env: gymnasium.Env) -> list[str]:
    """``check_env`` with its render part run for the render modes that can run here.

    check_env makes the env again in every declared render mode; ``human`` cannot open a
    window without a display (its one-line error is tested below), so where there is none
    that loop runs over the runnable modes only, with check_env's own render checker.

    Returns
    -------
    list of str
        The warnings raised, but the allowed ones.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
        if env.render_mode is not None:
            env_render_passive_checker(env)
        for mode in RUNNABLE_RENDER_MODES:
            other = env.spec.make(render_mode=mode)
            other.reset()
            env_render_passive_checker(other)
            other.close()
    allowed = (_ALLOWED_WARNING, _WRAPPED_WARNING)
    return [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
@pytest.mark.parametrize(
    ("env_name", "robot_name", "steps"), [("A", "sensors7", None), ("B", "sensors3", 66)]
)
def test_check_env_passes_unwrapped_and_with_the_time_limit(
    env_name: str, robot_name: str, steps: int | None, render_mode: str | None
) -> None:
    env = gymnasium.make(
        ENV_ID,
        env_name=env_name,
        robot_name=robot_name,
        max_episode_steps=steps,
        render_mode=render_mode,
    )
    assert isinstance(env, gymnasium.wrappers.TimeLimit)
    # the unwrapped env with its spec (check_env also remakes it in every render mode), then
    # the whole stack gymnasium.make returns, TimeLimit included
    assert check_env_here(env.unwrapped) == []
    assert check_env_here(env) == []


@pytest.mark.skipif(human_render_error() is None, reason="a display exists: human runs here")
def test_check_env_fails_here_only_for_the_human_window() -> None:
    # without skipping: the one failure is the human mode's no-display error
    env = gymnasium.make(ENV_ID)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RuntimeError, match="render_mode='human' needs"):
            check_env(env.unwrapped)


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
    with pytest.raises(ValueError, match="render_mode 'ascii' not supported; allowed: None, rgb"):
        TMazeEnv(env_a, robot7, render_mode="ascii")
    assert TMazeEnv(env_a, robot7).render() is None


# ---- the registration's TimeLimit ----------------------------------------------------------


def test_registration_limits_episodes_to_the_default_envs_length() -> None:
    spec = gymnasium.spec(ENV_ID)
    default = TMazeEnv.from_names()  # the env gymnasium.make(ENV_ID) builds: A, sensors7
    assert spec.max_episode_steps == DEFAULT_EPISODE_STEPS == default.max_episode_steps == 58
    env = gymnasium.make(ENV_ID)
    assert isinstance(env, gymnasium.wrappers.TimeLimit)
    assert env.spec.max_episode_steps == 58
    # the TimeLimit ends the episode exactly where the env does: scored, rewarded
    out = run(env, 0, np.tile([0.0, 17.0], (100, 1)))
    assert len(out["rew"]) == 58 and out["trunc"][-1] and not any(out["trunc"][:-1])
    assert "outcome" in out["info"][-1] and env.unwrapped.sim.t == env.unwrapped.sim.n_steps


def test_time_limit_truncates_at_max_episode_steps() -> None:
    env = gymnasium.make(ENV_ID, max_episode_steps=25)
    assert env.spec.max_episode_steps == 25
    out = run(env, 0, np.tile([0.0, 17.0], (100, 1)))
    assert out["trunc"] == [False] * 24 + [True]  # cut by the wrapper, before the horizon
    assert "outcome" not in out["info"][-1] and env.unwrapped.sim.t == 25


def test_each_env_id_limits_episodes_to_its_own_envs_length() -> None:
    assert tmaze.ENV_IDS[ENV_ID] == ("A", DEFAULT_EPISODE_STEPS)
    for env_id, (env_name, steps) in tmaze.ENV_IDS.items():
        assert gymnasium.spec(env_id).max_episode_steps == steps
        assert TMazeEnv.from_names(env_name).max_episode_steps == steps, env_id
        env = gymnasium.make(env_id, robot_name="sensors3")
        assert env.unwrapped.max_episode_steps == steps  # the id built its own env
        out = run(env, 0, np.tile([0.0, 17.0], (120, 1)))
        assert len(out["rew"]) == steps and "outcome" in out["info"][-1], env_id


def test_a_longer_env_gets_its_whole_episode_with_its_own_max_episode_steps() -> None:
    b = TMazeEnv.from_names("B", "sensors3")
    assert b.max_episode_steps == 66
    env = gymnasium.make(ENV_ID, env_name="B", robot_name="sensors3", max_episode_steps=66)
    out = run(env, 0, np.tile([0.0, 17.0], (100, 1)))
    assert len(out["rew"]) == 66 and "outcome" in out["info"][-1]
    # without it, TMaze-v0's (env A's) 58 steps cut B's episode before it is scored, as
    # documented: B has an id of its own for that
    short = run(gymnasium.make(ENV_ID, env_name="B"), 0, np.tile([0.0, 17.0], (100, 1)))
    assert len(short["rew"]) == 58 and "outcome" not in short["info"][-1]
    # -1 drops the wrapper; the env still ends itself
    bare = gymnasium.make(ENV_ID, env_name="B", max_episode_steps=-1)
    assert not isinstance(bare, gymnasium.wrappers.TimeLimit)
    assert len(run(bare, 0, np.tile([0.0, 17.0], (100, 1)))["rew"]) == 66


# ---- rendering ---------------------------------------------------------------------------


def _rollout(render_mode: str | None, env_name: str, robot_name: str, seed: int) -> dict:
    env = gymnasium.make(
        ENV_ID,
        env_name=env_name,
        robot_name=robot_name,
        render_mode=render_mode,
        max_episode_steps=-1,
    )
    actions = np.random.default_rng(seed).uniform([-15, 0], [15, 17], (100, 2))
    obs, info = env.reset(seed=seed)
    out = {"obs": [obs], "rew": [], "flags": [], "info": [info], "frames": [env.render()]}
    for a in actions:
        obs, rew, term, trunc, info = env.step(a)
        out["obs"].append(obs)
        out["rew"].append(rew)
        out["flags"].append((term, trunc))
        out["info"].append(info)
        out["frames"].append(env.render())
        if term or trunc:
            break
    out["rng"] = env.unwrapped.np_random.bit_generator.state
    return out


@pytest.mark.parametrize(
    ("env_name", "robot_name", "seed"), [("A", "sensors7", 4), ("B", "sensors3", 7)]
)
def test_rendering_leaves_the_episode_bit_identical(
    env_name: str, robot_name: str, seed: int
) -> None:
    plain = _rollout(None, env_name, robot_name, seed)
    drawn = _rollout("rgb_array", env_name, robot_name, seed)
    assert all(f is None for f in plain["frames"])
    assert all(f.dtype == np.uint8 and f.ndim == 3 for f in drawn["frames"])
    assert len(plain["obs"]) == len(drawn["obs"]) > 50
    for a, b in zip(plain["obs"], drawn["obs"], strict=True):
        assert a.tobytes() == b.tobytes()  # bit for bit
    assert plain["rew"] == drawn["rew"] and plain["flags"] == drawn["flags"]
    for a, b in zip(plain["info"], drawn["info"], strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], strict=True)
        assert a["pose"].tobytes() == b["pose"].tobytes()
    assert plain["rng"] == drawn["rng"]


def count(frame: np.ndarray, colour: str) -> int:
    """Pixels of exactly this layer colour."""
    return int((frame == np.array(COLOURS[colour], dtype=np.uint8)).all(axis=-1).sum())


RAY_COLOURS = (
    "ray_wall",
    "ray_sign",
    "ray_none",
    "pale_ray_wall",
    "pale_ray_sign",
    "pale_ray_none",
)


@pytest.mark.parametrize("sign_side", [0, 1])
def test_frames_draw_the_goal_arm_on_the_sign_side(sign_side: int, env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7, render_mode="rgb_array")
    env.reset(seed=0, options={"sign_side": sign_side})
    frame = env.render()
    goal = (frame == np.array(COLOURS["goal"], dtype=np.uint8)).all(axis=-1)
    renderer = env._renderer
    # the goal is the reward region: the arm beyond the corridor wall on the sign's side
    (_, left_col), (_, right_col) = (
        (int(v[0]) for v in renderer.pixels(np.array([[x, 0.0]])))
        for x in (env_a.corridor_left_x, env_a.corridor_right_x)
    )
    cols = np.flatnonzero(goal.any(axis=0))
    assert goal.sum() > 1000
    if sign_side == 0:
        assert cols.max() <= left_col
    else:
        assert cols.min() >= right_col
    bare = renderer.frame(env.sim.poses[0], sign_side, env.sim.sign_lit, goal=False)
    assert count(bare, "goal") == 0
    # the goal layer alone tells the two frames apart, only inside the goal arm
    differs = (bare != frame).any(axis=-1)
    assert differs.any() and not (differs & ~goal).any()


def test_frames_draw_the_path_driven_so_far(env_a, robot7) -> None:
    env = TMazeEnv(env_a, robot7, render_mode="rgb_array")
    _, info = env.reset(seed=2, options={"sign_side": 0})
    start = info["pose"][:2].copy()
    assert count(env.render(), "path") == 0  # nothing driven yet
    for _ in range(env_a.warmup_steps):
        env.step(np.array([0.0, 17.0]))
    assert count(env.render(), "path") == 0  # the stand-still drives nowhere
    counts = []
    for _ in range(6):
        _, _, _, _, info = env.step(steer_to_arm(info, 0, env_a))
        counts.append(count(frame := env.render(), "path"))
    assert counts[0] > 0 and all(b > a for a, b in itertools.pairwise(counts))  # it grows
    renderer = env._renderer
    row, col = (int(v[0]) for v in renderer.pixels(start[None]))
    near_start = frame[row - 2 : row + 3, col - 2 : col + 3]
    assert count(near_start, "path") > 0  # it starts where the episode did
    no_path = renderer.frame(env.sim.poses[0], 0, env.sim.sign_lit, path=None)
    assert count(no_path, "path") == 0 and (no_path != frame).any()
    env.reset(seed=2)
    assert count(env.render(), "path") == 0  # a new episode, a new path


def test_frames_draw_every_ray_to_its_hit_and_mark_the_ones_that_see_the_sign(
    env_a, robot7
) -> None:
    env = TMazeEnv(env_a, robot7, render_mode="rgb_array")
    _, info = env.reset(seed=0, options={"sign_side": 1})
    geometry, sim = env.sim.geometry, env.sim
    saw_sign = 0
    while True:
        frame = env.render()
        pose, lit = sim.poses[0], sim.sign_lit
        ends, hit, sees, read = ray_hits(geometry, robot7, pose, 1, lit)
        assert ends.shape == (robot7.n_sensors * robot7.rays_per_sensor, 2)
        # rays end on a wall where they hit, at their full length where they do not
        wall, _ = geometry.wall_distance(ends[hit])
        np.testing.assert_allclose(wall, 0.0, atol=1e-9)
        reach = np.hypot(*(ends - pose[:2]).T)
        np.testing.assert_allclose(reach[~hit], robot7.radius + robot7.sensor_range)
        # the ray a sensor reports is the one the sensors read: same distance, same sign
        clean, sees_sign = read_sensors(geometry, robot7, pose[None], np.array([1]), lit)
        distance = np.clip((reach[read] - robot7.radius) / robot7.sensor_range, 0.0, 1.0)
        np.testing.assert_allclose(distance, clean[0, : robot7.n_sensors], atol=1e-12)
        np.testing.assert_array_equal(sees[read], sees_sign[0])
        np.testing.assert_array_equal(sees_sign[0], info["sees_sign"])
        # the frame: ray pixels exist, the sign colour exactly when a sensor reads the sign
        assert sum(count(frame, c) for c in RAY_COLOURS) > 100
        assert (count(frame, "ray_sign") > 0) == bool(info["sees_sign"].any())
        assert (count(frame, "pale_ray_sign") > 0) == bool((sees & ~read).any())
        saw_sign += bool(info["sees_sign"].any())
        if sim.t >= sim.n_steps:
            break
        _, _, _, _, info = env.step(steer_to_arm(info, 1, env_a))
    assert saw_sign > 0  # the frames above did show a sign-seeing ray
    no_rays = env._renderer.frame(
        sim.poses[0], 1, sim.sign_lit, path=np.array(env._path), rays=False
    )
    assert sum(count(no_rays, c) for c in RAY_COLOURS) == 0


def test_renderer_caches_the_static_layers_and_frames_are_fresh(env_b, robot3) -> None:
    renderer = FrameRenderer(BatchSim(env_b, robot3).geometry, robot3)
    pose = np.array([env_b.start_x, env_b.start_y, 90.0])
    a = renderer.frame(pose, 0)
    assert renderer.background(0) is renderer.background(0)  # drawn once
    assert not renderer.background(0).flags.writeable
    a[:] = 0  # a caller's frame is its own
    np.testing.assert_array_equal(renderer.frame(pose, 0), renderer.frame(pose, 0))
    assert renderer.frame(pose, 0).any()
    assert a.shape == renderer.shape and renderer.shape[0] > renderer.shape[1] // 2  # B is tall


# ---- the human window --------------------------------------------------------------------


def test_human_mode_without_a_display_is_a_one_line_error(monkeypatch, env_a, robot7) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    for make in (
        lambda: gymnasium.make(ENV_ID, render_mode="human"),
        lambda: TMazeEnv(env_a, robot7, render_mode="human"),
    ):
        with pytest.raises(RuntimeError) as err:
            make()
        message = str(err.value)
        assert "\n" not in message
        assert "render_mode='human' needs a display" in message and "$DISPLAY" in message
        assert "render_mode='rgb_array'" in message


def test_human_mode_with_a_non_interactive_backend_is_a_one_line_error() -> None:
    # a display, but a backend that cannot open windows; in a process of its own, as
    # matplotlib's backend is process-wide
    code = (
        "import gymnasium, tmaze\n"
        "try:\n"
        "    gymnasium.make(tmaze.ENV_ID, render_mode='human')\n"
        "except RuntimeError as err:\n"
        "    print(err)\n"
    )
    env = {**os.environ, "DISPLAY": ":0", "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    message = done.stdout.rstrip("\n")
    assert "\n" not in message and "interactive matplotlib backend" in message
    assert "'agg'" in message and "render_mode='rgb_array'" in message


@pytest.mark.skipif(human_render_error() is not None, reason="no display here")
def test_human_mode_shows_the_frames_in_a_window() -> None:
    import matplotlib.pyplot as plt

    env = gymnasium.make(ENV_ID, render_mode="human")
    before = set(plt.get_fignums())
    env.reset(seed=0)
    opened = set(plt.get_fignums()) - before
    assert len(opened) == 1  # reset drew the first frame
    window = env.unwrapped._window
    for _ in range(3):
        env.step(np.array([0.0, 17.0]))
    assert env.render() is None
    shown = window._image.get_array()
    expected = env.unwrapped._renderer.frame(
        env.unwrapped.sim.poses[0],
        int(env.unwrapped.sim.sign_side[0]),
        env.unwrapped.sim.sign_lit,
        path=np.array(env.unwrapped._path),
    )
    np.testing.assert_array_equal(np.asarray(shown), expected)  # the current frame
    env.close()
    env.close()  # idempotent
    assert set(plt.get_fignums()) == before


def test_the_example_frames_script_writes_the_documented_figure(tmp_path) -> None:
    import matplotlib.image

    from experiments import gym_frame

    sign_frame, last_frame, info = gym_frame.expert_frames("B", "sensors7", seed=0, sign_side=1)
    assert info["outcome"] == "right" and info["is_success"]  # the whole, scored B episode
    assert count(sign_frame, "ray_sign") > 0 and count(last_frame, "path") > 0
    out = tmp_path / "frames.png"
    gym_frame.main(["--out", str(out)])
    written = matplotlib.image.imread(out)
    h, w = sign_frame.shape[:2]
    assert written.shape[:2] == (h, 2 * w + 6)
    # the committed figure is this command's output: same size, same layers and colours
    # (regenerate it if not); pixels may move a little where another CPU kind's libm rounds
    # a trajectory differently, so the exact comparison is of the colours drawn
    committed = matplotlib.image.imread(Path(__file__).parents[1] / gym_frame.DEFAULT_OUT)
    assert committed.shape == written.shape

    def layers(image: np.ndarray) -> set[str]:
        rgb = np.round(image[..., :3] * 255).astype(np.uint8)
        return {name for name in COLOURS if count(rgb, name) > 0}

    assert layers(committed) == layers(written) >= {"goal", "path", "ray_sign", "sign", "body"}
    assert (committed != written).any(axis=-1).mean() < 0.02
