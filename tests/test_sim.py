"""Closed-form, reference and fuzz checks of the batched simulator (world, robot, task rules).

Noise-free cases switch the noise off with ``dataclasses.replace`` on the real configs, so the
expected numbers follow from the geometry in ``conf/env`` by hand.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tmaze.config import EnvConfig, RobotConfig
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import LEFT, NEITHER, RIGHT, UNLIT, MazeGeometry
from tmaze.sim.sensors import read_sensors
from tmaze.sim.world import (
    build_space,
    pymunk_inside,
    pymunk_is_free,
    pymunk_read_sensors,
    pymunk_wall_distance,
)


def make_rngs(seed: int, n: int) -> list[np.random.Generator]:
    """``n`` independent per-robot generators under ``seed``."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


def quiet(env: EnvConfig, robot: RobotConfig) -> tuple[EnvConfig, RobotConfig]:
    """No start jitter, no sensor or actuator noise: every number is closed-form."""
    env = replace(env, start_jitter_xy=0.0, start_jitter_heading_deg=0.0)
    robot = replace(robot, sensor_noise=0.0, turn_noise_deg=0.0, speed_noise=0.0)
    return env, robot


def single_ray(robot: RobotConfig, n_sensors: int = 3) -> RobotConfig:
    """One ray per sensor position: readings are exact distances along the sensor axes."""
    return replace(robot, n_sensors=n_sensors, rays_per_sensor=1)


def skip_warmup(sim: BatchSim) -> None:
    zeros = np.zeros((sim.batch_size, 2))
    for _ in range(sim.env.warmup_steps):
        sim.step(zeros)


def random_free_poses(
    geometry: MazeGeometry, radius: float, n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` poses uniform over the free space (rejection sampling), headings uniform."""
    e = geometry.env
    top = e.junction_y + e.arm_width
    out = np.empty((0, 2))
    while out.shape[0] < n:
        xy = np.column_stack(
            [rng.uniform(e.arm_left_end_x, e.arm_right_end_x, 4 * n), rng.uniform(0, top, 4 * n)]
        )
        out = np.concatenate([out, xy[geometry.is_free(xy, radius)]])
    return np.column_stack([out[:n], rng.uniform(-180.0, 180.0, n)])


# --- robot kinematics, closed form ---------------------------------------------------------


@pytest.mark.parametrize(
    ("env_name", "n", "speed"), [("A", 12, 15.0), ("B", 20, 17.0), ("A", 7, 0.5)]
)
def test_drive_straight_n_steps_covers_n_times_speed(
    env_name: str, n: int, speed: float, env_a, env_b, robot7
) -> None:
    env, robot = quiet(env_a if env_name == "A" else env_b, robot7)
    sim = BatchSim(env, robot)
    sim.reset(np.array([0]), make_rngs(0, 1))
    skip_warmup(sim)
    start = sim.poses[0].copy()
    for _ in range(n):
        _, collided = sim.step(np.array([[0.0, speed]]))
        assert not collided.any()
    moved = sim.poses[0, :2] - start[:2]
    assert np.linalg.norm(moved) == pytest.approx(n * speed, abs=1e-9)
    assert moved[1] == pytest.approx(n * speed, abs=1e-9)  # straight up the corridor (90 deg)
    assert sim.poses[0, 2] == pytest.approx(env.start_heading_deg, abs=1e-12)


def test_turn_in_place_adds_up_and_clips(env_a, robot7) -> None:
    env, robot = quiet(env_a, robot7)
    sim = BatchSim(env, robot)
    sim.reset(np.array([1]), make_rngs(0, 1))
    skip_warmup(sim)
    start = sim.poses[0].copy()
    for _ in range(10):
        sim.step(np.array([[7.0, 0.0]]))
    assert sim.poses[0, 2] == pytest.approx(start[2] + 70.0, abs=1e-9)
    # a command beyond the limit turns by exactly the limit
    sim.step(np.array([[1e9, 0.0]]))
    assert sim.poses[0, 2] == pytest.approx(start[2] + 70.0 + robot.max_turn_deg, abs=1e-9)
    np.testing.assert_array_equal(sim.poses[0, :2], start[:2])


def test_oblique_collision_steps_back_and_turns_away_from_the_wall(env_a, robot7) -> None:
    env, robot = quiet(env_a, robot7)
    sim = BatchSim(env, robot)
    sim.reset(np.array([0]), make_rngs(0, 1))
    skip_warmup(sim)
    sim.step(np.array([[-15.0, 0.0]]))
    sim.step(np.array([[-15.0, 0.0]]))  # heading 60 deg: towards the right corridor wall
    h = np.deg2rad(60.0)
    direction = np.array([np.cos(h), np.sin(h)])
    free_limit = env.corridor_right_x - robot.radius
    k = int((free_limit - env.start_x) // (robot.max_speed * direction[0]))  # free steps
    for _ in range(k):
        _, collided = sim.step(np.array([[0.0, np.inf]]))
        assert not collided.any()
    before = sim.poses[0].copy()
    _, collided = sim.step(np.array([[0.0, np.inf]]))
    assert collided[0]
    expected_xy = before[:2] - robot.collision_step_back * direction
    np.testing.assert_allclose(sim.poses[0, :2], expected_xy, atol=1e-9)
    # the wall is on the robot's right: it turns left (counter-clockwise, +)
    assert sim.poses[0, 2] == pytest.approx(60.0 + robot.collision_turn_deg, abs=1e-9)


def test_head_on_collision_changes_heading_by_the_collision_turn(env_a, robot7) -> None:
    env, robot = quiet(env_a, robot7)
    sim = BatchSim(env, robot)
    sim.reset(np.array([0]), make_rngs(0, 1))
    skip_warmup(sim)
    hits = 0
    while sim.t < sim.n_steps:
        before = sim.poses[0].copy()
        _, collided = sim.step(np.array([[0.0, robot.max_speed]]))
        if collided[0] and hits == 0:
            hits += 1
            assert abs(abs(sim.poses[0, 2] - before[2]) - robot.collision_turn_deg) < 1e-9
            assert sim.poses[0, 1] == pytest.approx(before[1] - robot.collision_step_back)
    assert hits == 1  # driving into the top wall of the arms collides (and goes on)
    assert sim.t == sim.n_steps


# --- sensors, closed form ------------------------------------------------------------------


@pytest.mark.parametrize("xy", [(350.0, 40.0), (322.5, 30.0), (387.0, 140.0), (311.0, 11.0)])
def test_single_ray_distances_are_wall_range_over_sensor_range(xy, geometry_a, robot3) -> None:
    robot = single_ray(robot3)
    x, y = xy
    e = geometry_a.env
    top = e.junction_y + e.arm_width
    readings, _ = read_sensors(geometry_a, robot, np.array([[x, y, 90.0]]), np.array([0]))
    # sensor 0 looks right (-90 deg), 1 ahead, 2 left (+90 deg)
    walls = [e.corridor_right_x - x, top - y, x - e.corridor_left_x]
    expected = [(d - robot.radius) / robot.sensor_range for d in walls]
    np.testing.assert_allclose(readings[0, :3], expected, atol=1e-12)


def test_cone_reports_the_nearest_of_its_rays(geometry_a, robot3) -> None:
    # facing +x at height y: the -90 deg cone looks at the bottom wall, whose nearest point is
    # straight below (the centre ray); the 0 deg cone looks at the right wall
    x, y = 360.0, 30.0
    readings, _ = read_sensors(geometry_a, robot3, np.array([[x, y, 0.0]]), np.array([1]))
    e = geometry_a.env
    assert readings[0, 0] == pytest.approx((y - robot3.radius) / robot3.sensor_range, abs=1e-12)
    assert readings[0, 1] == pytest.approx(
        (e.corridor_right_x - x - robot3.radius) / robot3.sensor_range, abs=1e-12
    )


def test_nothing_in_range_reads_one_and_empty_hue(geometry_b, robot3, robot7) -> None:
    robot = replace(single_ray(robot3, n_sensors=1), empty_hue=0.25)
    e = geometry_b.env
    pose = np.array([[350.0, 40.0, 90.0]])
    far = e.junction_y + e.arm_width - 40.0  # env B: the far wall, beyond the sensor range
    assert far - robot.radius > robot.sensor_range
    readings, sees = read_sensors(geometry_b, robot, pose, np.array([0]))
    np.testing.assert_array_equal(readings[0], [1.0, 0.25])
    assert not sees.any()
    # the same view with a longer range sees the wall: the saturation is the range, no more
    longer = replace(robot, sensor_range=400.0)
    readings, _ = read_sensors(geometry_b, longer, pose, np.array([0]))
    assert readings[0, 0] == pytest.approx((far - robot.radius) / 400.0, abs=1e-12)
    assert readings[0, 1] == geometry_b.env.wall_hue
    # the 7-sensor robot's forward cone (80..100 deg) passes the junction and sees nothing
    readings, _ = read_sensors(geometry_b, robot7, pose, np.array([0]))
    assert readings[0, 3] == 1.0
    assert readings[0, 7 + 3] == robot7.empty_hue


@pytest.mark.parametrize("robot_name", ["single", "robot7"])
def test_sign_reads_sign_hue_and_walls_wall_hue(robot_name, geometry_a, robot3, robot7) -> None:
    robot = single_ray(robot3) if robot_name == "single" else robot7
    n = robot.n_sensors
    e = geometry_a.env
    y = 0.5 * (e.sign_y_min + e.sign_y_max)
    pose = np.array([[350.0, y, 90.0], [350.0, y, 90.0]])
    readings, sees = read_sensors(geometry_a, robot, pose, np.array([0, 1]))
    hue = readings[:, n:]
    # sign left (row 0): the leftmost sensor (+90 deg) sees red, the rightmost blue
    assert hue[0, -1] == e.sign_hue and hue[0, 0] == e.wall_hue
    assert hue[1, 0] == e.sign_hue and hue[1, -1] == e.wall_hue
    assert sees[0, -1] and not sees[0, 0] and sees[1, 0] and not sees[1, -1]
    # the forward-looking sensor sees the far wall, blue, whatever the sign side
    assert (hue[:, n // 2] == e.wall_hue).all()
    # deep in the left arm looking at its end wall: blue
    arm = np.array([[e.arm_left_end_x + 60.0, e.junction_y + 50.0, 180.0]])
    readings, sees = read_sensors(geometry_a, robot, arm, np.array([0]))
    assert readings[0, n + n // 2] == e.wall_hue
    assert readings[0, n // 2] == pytest.approx((60.0 - robot.radius) / robot.sensor_range)
    assert not sees.any()


@pytest.mark.parametrize("robot_name", ["single", "robot7"])
def test_unlit_sign_reads_as_the_wall_it_is_set_in(robot_name, geometry_a, robot3, robot7) -> None:
    robot = single_ray(robot3) if robot_name == "single" else robot7
    n, front = robot.n_sensors, robot.n_sensors // 2
    e = geometry_a.env
    y = 0.5 * (e.sign_y_min + e.sign_y_max)
    # looking straight at the sign: at the left wall (sign left), at the right wall (sign right)
    poses = np.array([[350.0, y, 180.0], [350.0, y, 0.0]])
    sides = np.array([LEFT, RIGHT])
    lit, lit_sees = read_sensors(geometry_a, robot, poses, sides, sign_lit=True)
    dark, dark_sees = read_sensors(geometry_a, robot, poses, sides, sign_lit=False)
    assert (lit[:, n + front] == e.sign_hue).all() and lit_sees[:, front].all()
    assert (dark[:, n + front] == e.wall_hue).all()
    assert not dark_sees.any()
    # lit is the default
    np.testing.assert_array_equal(read_sensors(geometry_a, robot, poses, sides)[0], lit)
    # the light changes colours only: the same distances, the wall's hue where the sign was
    np.testing.assert_array_equal(dark[:, :n], lit[:, :n])
    np.testing.assert_array_equal(dark[:, n:], np.where(lit_sees, e.wall_hue, lit[:, n:]))


def test_geometry_has_a_lit_row_per_side_and_an_unlit_row(geometry_a, geometry_b) -> None:
    for g in (geometry_a, geometry_b):
        e = g.env
        assert g.hues.shape == g.is_sign.shape == (3, g.n_segments)
        for side, x in ((LEFT, e.corridor_left_x), (RIGHT, e.corridor_right_x)):
            # one sign segment, on that side's corridor wall, over the sign's stretch
            (k,) = np.flatnonzero(g.is_sign[side])
            assert g.starts[k, 0] == g.ends[k, 0] == x
            assert sorted([g.starts[k, 1], g.ends[k, 1]]) == [e.sign_y_min, e.sign_y_max]
            np.testing.assert_array_equal(
                g.hues[side], np.where(g.is_sign[side], e.sign_hue, e.wall_hue)
            )
        assert not g.is_sign[UNLIT].any()
        assert (g.hues[UNLIT] == e.wall_hue).all()


def test_noisy_readings_stay_in_unit_interval(env_a, robot7) -> None:
    sim = BatchSim(env_a, robot7, sensor_noise=0.5)  # large σ: clipping must act
    rngs = make_rngs(3, 64)
    obs = [sim.reset(np.arange(64) % 2, rngs)]
    cmd = np.random.default_rng(0).uniform(-20, 20, (sim.n_steps, 64, 2))
    for t in range(sim.n_steps):
        obs.append(sim.step(cmd[t])[0])
    obs = np.array(obs)
    assert obs.min() == 0.0 and obs.max() == 1.0  # clipped, not wrapped or scaled
    assert ((obs >= 0) & (obs <= 1)).all()


def test_clean_colours_are_wall_sign_or_empty(geometry_b, robot7) -> None:
    rng = np.random.default_rng(5)
    poses = random_free_poses(geometry_b, robot7.radius, 2000, rng)
    readings, sees = read_sensors(geometry_b, robot7, poses, rng.integers(0, 2, 2000))
    assert ((readings >= 0) & (readings <= 1)).all()
    e = geometry_b.env
    hues = readings[:, robot7.n_sensors :]
    assert np.isin(hues, [e.wall_hue, e.sign_hue, robot7.empty_hue]).all()
    np.testing.assert_array_equal(hues == e.sign_hue, sees)
    assert sees.any() and (hues == robot7.empty_hue).any()  # both cases occur


# --- pymunk reference ----------------------------------------------------------------------


@pytest.mark.parametrize("env_name", ["A", "B"])
@pytest.mark.parametrize("robot_name", ["sensors3", "sensors7"])
@pytest.mark.parametrize("sign_lit", [True, False], ids=["lit", "unlit"])
def test_fast_sensors_agree_with_pymunk(
    env_name, robot_name, sign_lit, env_a, env_b, robot3, robot7
) -> None:
    geometry = MazeGeometry.from_config(env_a if env_name == "A" else env_b)
    robot = robot3 if robot_name == "sensors3" else robot7
    rng = np.random.default_rng(11)
    n = 500
    poses = random_free_poses(geometry, robot.radius, n, rng)
    sides = rng.integers(0, 2, n)
    fast, fast_sees = read_sensors(geometry, robot, poses, sides, sign_lit)
    worlds = [build_space(geometry, s, sign_lit) for s in (0, 1)]
    ref = np.array(
        [
            pymunk_read_sensors(geometry, robot, p, int(s), world=worlds[s])
            for p, s in zip(poses, sides, strict=True)
        ]
    )
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)
    # the comparison covers the interesting cases: sign seen (lit), saturated, near contact
    k = robot.n_sensors
    assert (ref[:, k:] == geometry.env.sign_hue).any() == sign_lit
    assert fast_sees.any() == sign_lit
    if env_name == "B":  # in A's 600 d.u. arms the cones always hit a side wall in range
        assert (ref[:, :k] == 1.0).any()
    assert (ref[:, :k] < 0.02).any()


def test_pymunk_read_sensors_builds_its_own_space(geometry_a, robot3) -> None:
    pose = np.array([350.0, 75.0, 90.0])
    for side in (0, 1):
        fast, _ = read_sensors(geometry_a, robot3, pose[None], np.array([side]))
        np.testing.assert_allclose(pymunk_read_sensors(geometry_a, robot3, pose, side), fast[0])
    # beside the sign, the space it builds is lit or not as asked
    e = geometry_a.env
    beside = np.array([350.0, 0.5 * (e.sign_y_min + e.sign_y_max), 90.0])
    for side in (0, 1):
        for lit in (True, False):
            fast, _ = read_sensors(geometry_a, robot3, beside[None], np.array([side]), lit)
            ref = pymunk_read_sensors(geometry_a, robot3, beside, side, sign_lit=lit)
            np.testing.assert_allclose(ref, fast[0])
            assert (ref[robot3.n_sensors :] == e.sign_hue).any() == lit


def test_build_space_maps_every_segment_once(geometry_a) -> None:
    space, shapes = build_space(geometry_a, 1)
    assert len(space.shapes) == geometry_a.n_segments == len(shapes)
    assert sorted(i for i, _ in shapes.values()) == list(range(geometry_a.n_segments))
    for shape, (i, hue) in shapes.items():
        assert shape.radius == 0.0 and shape.body.body_type == shape.body.STATIC
        np.testing.assert_array_equal(tuple(shape.a), geometry_a.starts[i])
        np.testing.assert_array_equal(tuple(shape.b), geometry_a.ends[i])
        assert hue == geometry_a.hues[1, i]
    with pytest.raises(ValueError, match="sign_side"):
        build_space(geometry_a, 2)
    # unlit, every segment (the sign's stretch included) has the wall's hue
    for side in (0, 1):
        _, shapes = build_space(geometry_a, side, sign_lit=False)
        assert sorted(i for i, _ in shapes.values()) == list(range(geometry_a.n_segments))
        assert {hue for _, hue in shapes.values()} == {geometry_a.env.wall_hue}


@pytest.mark.parametrize("env_name", ["A", "B"])
def test_free_space_distances_agree_with_pymunk(env_name, env_a, env_b, robot7) -> None:
    geometry = MazeGeometry.from_config(env_a if env_name == "A" else env_b)
    space, _ = build_space(geometry, 0)
    e = geometry.env
    rng = np.random.default_rng(2)
    # inside and outside the maze, free and not
    xy = np.column_stack(
        [
            rng.uniform(e.arm_left_end_x - 50, e.arm_right_end_x + 50, 3000),
            rng.uniform(-50, e.junction_y + e.arm_width + 50, 3000),
        ]
    )
    dist, _ = geometry.wall_distance(xy)
    np.testing.assert_allclose(dist, pymunk_wall_distance(space, xy), rtol=0, atol=1e-9)
    inside = pymunk_inside(space, xy)
    np.testing.assert_array_equal(geometry.inside(xy), inside)
    assert inside.any() and not inside.all()
    free = pymunk_is_free(space, xy, robot7.radius)
    np.testing.assert_array_equal(geometry.is_free(xy, robot7.radius), free)
    assert free.any() and (inside & ~free).any()


# --- fuzz ----------------------------------------------------------------------------------


def wild_commands(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Commands of every kind a diverged controller may send, mixed per entry."""
    pool = np.stack(
        [
            rng.uniform(-40.0, 40.0, shape),
            rng.standard_normal(shape) * 1e6,
            np.full(shape, np.nan),
            np.full(shape, np.inf),
            np.full(shape, -np.inf),
            np.full(shape, 1e308),
            np.zeros(shape),
        ]
    )
    pick = rng.integers(0, pool.shape[0], shape)
    return np.take_along_axis(pool, pick[None], axis=0)[0]


@pytest.mark.parametrize("env_name", ["A", "B"])
@pytest.mark.parametrize("noisy", [False, True])
def test_random_command_fuzz_never_leaves_free_space(env_name, noisy, env_a, env_b, robot7) -> None:
    env = env_a if env_name == "A" else env_b
    robot = robot7
    if noisy:  # very noisy actuators: moves long enough to jump a wall if unchecked
        robot = replace(robot7, turn_noise_deg=90.0, speed_noise=25.0)
    sim = BatchSim(env, robot)
    geometry = sim.geometry
    space, _ = build_space(geometry, 0)
    b = 60
    rng = np.random.default_rng(100 + noisy)
    sim.reset(rng.integers(0, 2, b), make_rngs(7, b))
    collisions = 0
    visited = [sim.poses.copy()]
    while sim.t < sim.n_steps:
        obs, collided = sim.step(wild_commands(rng, (b, 2)))
        collisions += int(collided.sum())
        assert np.isfinite(sim.poses).all()
        assert geometry.is_free(sim.poses[:, :2], robot.radius).all()
        assert ((obs >= 0) & (obs <= 1)).all()
        visited.append(sim.poses.copy())
    visited = np.concatenate(visited)
    assert pymunk_is_free(space, visited[:, :2], robot.radius).all()
    assert sim.t == sim.n_steps and sim.batch_size == b  # collisions ended no episode
    assert collisions > 0.05 * b * env.horizon  # the fuzz does hit walls, often
    assert (visited[:, 1] > env.junction_y).any()  # and reaches the junction


def test_nan_command_is_a_zero_command_and_inf_the_limit(env_a, robot7) -> None:
    b = 40
    rng = np.random.default_rng(9)
    base = rng.uniform(-20.0, 20.0, (env_a.horizon, b, 2))
    mask = rng.random(base.shape) < 0.3
    pos_inf = rng.random(base.shape) < 0.1
    neg_inf = rng.random(base.shape) < 0.1
    lo = np.array([-robot7.max_turn_deg, robot7.min_speed])
    hi = np.array([robot7.max_turn_deg, robot7.max_speed])

    def run(cmds: np.ndarray) -> np.ndarray:
        sim = BatchSim(env_a, robot7)
        sim.reset(np.arange(b) % 2, make_rngs(4, b))
        skip_warmup(sim)
        poses = []
        for c in cmds:
            sim.step(c)
            poses.append(sim.poses.copy())
        return np.array(poses)

    weird = np.where(mask, np.nan, base)
    weird = np.where(pos_inf, np.inf, weird)
    weird = np.where(neg_inf, -np.inf, weird)
    plain = np.where(mask, 0.0, base)
    plain = np.where(pos_inf, hi, plain)
    plain = np.where(neg_inf, lo, plain)
    np.testing.assert_array_equal(run(weird), run(plain))
    assert not np.array_equal(run(weird), run(base))  # the substitution does matter


# --- starting state and phases -------------------------------------------------------------


def test_start_jitter_is_within_bounds_and_used(env_a, robot7) -> None:
    b = 2000
    sim = BatchSim(env_a, robot7)
    sim.reset(np.arange(b) % 2, make_rngs(1, b))
    dev = sim.poses - [env_a.start_x, env_a.start_y, env_a.start_heading_deg]
    bound = np.array([env_a.start_jitter_xy] * 2 + [env_a.start_jitter_heading_deg])
    assert (np.abs(dev) <= bound).all()
    assert (np.abs(dev).max(axis=0) > 0.98 * bound).all()  # the whole range is used
    assert (np.abs(dev.mean(axis=0)) < 0.05 * bound).all()  # centred
    assert sim.geometry.is_free(sim.poses[:, :2], robot7.radius).all()


def test_robot_stands_still_during_warmup_whatever_the_commands(env_a, robot7) -> None:
    b = 30
    sim = BatchSim(env_a, robot7)
    obs0 = sim.reset(np.arange(b) % 2, make_rngs(2, b))
    start = sim.poses.copy()
    rng = np.random.default_rng(0)
    observations = [obs0]
    for _ in range(env_a.warmup_steps):
        observations.append(sim.step(wild_commands(rng, (b, 2)))[0])
        np.testing.assert_array_equal(sim.poses, start)
    # sensors still read: fresh noise every step around the same clean reading
    assert not np.array_equal(observations[0], observations[-1])
    sim.step(np.tile([0.0, robot7.max_speed], (b, 1)))
    assert (np.linalg.norm(sim.poses[:, :2] - start[:, :2], axis=1) > 10.0).all()


#: The paper's cue is "received while driving": at most this fraction of episodes may have
#: the sign in view during the stand-still (experiments/calibrate.py, MAX_CUE_WARMUP_RATE).
MAX_CUE_WARMUP_RATE = 0.02


def sign_in_view_driving_straight(
    env: EnvConfig, robot: RobotConfig, seed: int, n: int = 2000
) -> np.ndarray:
    """Whether the sign is in view at every observation, shape (n, T + 1), of ``n`` jittered
    starts that stand through the warm-up, then drive straight up (turn 0, full speed)."""
    sim = BatchSim(env, robot)
    sim.reset(np.arange(n) % 2, make_rngs(seed, n))
    seen = [sim.sees_sign.any(axis=1)]
    straight = np.tile([0.0, robot.max_speed], (n, 1))
    while sim.t < sim.n_steps:
        sim.step(straight)
        seen.append(sim.sees_sign.any(axis=1))
    return np.array(seen).T


@pytest.mark.parametrize(
    ("env_name", "robot_name", "seed"),
    [("A", "sensors3", 31), ("A", "sensors7", 32), ("B", "sensors3", 33), ("B", "sensors7", 34)],
)
def test_the_sign_is_seen_while_driving_not_during_the_warmup(
    env_name, robot_name, seed, env_a, env_b, robot3, robot7
) -> None:
    env = env_a if env_name == "A" else env_b
    robot = robot3 if robot_name == "sensors3" else robot7
    assert env.sign_lit_from == "drive"  # the shipped world
    assert robot.max_speed == 17.0
    w = env.warmup_steps
    seen = sign_in_view_driving_straight(env, robot, seed)
    assert seen[:, :w].any(axis=1).mean() <= MAX_CUE_WARMUP_RATE
    # driving straight up, most episodes see it; most of them after the first move, too
    assert seen[:, w:].any(axis=1).mean() >= 0.95
    assert seen[:, w + 1 :].any(axis=1).mean() >= 0.9
    # lit from the start, the same episodes drive the same and see the sign at every
    # stand-still observation exactly when they see it at the first driving one (same pose)
    standstill = sign_in_view_driving_straight(replace(env, sign_lit_from="start"), robot, seed)
    np.testing.assert_array_equal(standstill[:, w:], seen[:, w:])
    np.testing.assert_array_equal(standstill[:, :w], np.repeat(seen[:, w : w + 1], w, axis=1))
    if robot.n_sensors == 7:  # the +-60 deg sensors look at the sign stretch from the start
        assert standstill[:, :w].any(axis=1).mean() > 5 * MAX_CUE_WARMUP_RATE


def test_the_light_comes_on_with_the_first_driving_observation(env_a, robot7) -> None:
    env, robot = quiet(env_a, robot7)
    assert env.sign_lit_from == "drive"
    n, w = robot.n_sensors, env.warmup_steps
    sides = np.array([LEFT, RIGHT])
    sim = BatchSim(env, robot)
    obs, seen, lit = [sim.reset(sides, make_rngs(0, 2))], [sim.sees_sign.copy()], [sim.sign_lit]
    start = sim.poses.copy()
    for _ in range(w):
        obs.append(sim.step(np.tile([0.0, robot.max_speed], (2, 1)))[0])
        seen.append(sim.sees_sign.copy())
        lit.append(sim.sign_lit)
    obs, seen = np.array(obs), np.array(seen)  # (w + 1, 2, ...)
    np.testing.assert_array_equal(sim.poses, start)  # observation w: still the start pose
    assert lit == [False] * w + [True]
    # the warm-up saw the unlit maze, the first driving observation the lit one
    dark, _ = read_sensors(sim.geometry, robot, start, sides, sign_lit=False)
    bright, _ = read_sensors(sim.geometry, robot, start, sides, sign_lit=True)
    np.testing.assert_array_equal(obs[:w], np.broadcast_to(dark, obs[:w].shape))
    np.testing.assert_array_equal(obs[w], bright)
    assert not seen[:w].any() and (obs[:w, :, n:] != env.sign_hue).all()
    # at (350, 20) facing up, the +60 deg sensor's cone meets the left wall at y = 43..49
    # (the sign, 30..50), the -60 deg one the right wall
    plus60, minus60 = n - 2, 1
    assert seen[w, 0, plus60] and seen[w, 1, minus60]
    assert obs[w, 0, n + plus60] == obs[w, 1, n + minus60] == env.sign_hue
    # lit from the start, the very first observation is the one the drive world sees at w
    standstill = BatchSim(replace(env, sign_lit_from="start"), robot)
    np.testing.assert_array_equal(standstill.reset(sides, make_rngs(0, 2)), obs[w])
    assert standstill.sign_lit


# --- determinism and noise streams ---------------------------------------------------------


def run_episode(
    env: EnvConfig, robot: RobotConfig, sides: np.ndarray, rngs: list[np.random.Generator]
) -> tuple[np.ndarray, np.ndarray]:
    """Observations and poses of one closed-loop episode with a reactive wall-avoider."""
    sim = BatchSim(env, robot)
    obs = sim.reset(sides, rngs)
    n = robot.n_sensors
    all_obs, all_poses = [obs], [sim.poses.copy()]
    while sim.t < sim.n_steps:
        # steer away from the nearer side wall, slow down when something is ahead: the
        # commands depend on each robot's own readings only
        turn = 40.0 * (obs[:, n - 1] - obs[:, 0])
        speed = 17.0 * obs[:, n // 2]
        obs, _ = sim.step(np.column_stack([turn, speed]))
        all_obs.append(obs)
        all_poses.append(sim.poses.copy())
    return np.array(all_obs), np.array(all_poses)


def test_same_generators_same_trajectories(env_b, robot7) -> None:
    sides = np.arange(20) % 2
    a = run_episode(env_b, robot7, sides, make_rngs(5, 20))
    b = run_episode(env_b, robot7, sides, make_rngs(5, 20))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("k", [0, 17, 49])
def test_episode_alone_equals_episode_in_a_batch(k, env_a, robot3) -> None:
    sides = (np.arange(50) * 7) % 2
    obs, poses = run_episode(env_a, robot3, sides, make_rngs(8, 50))
    alone_obs, alone_poses = run_episode(env_a, robot3, sides[k : k + 1], [make_rngs(8, 50)[k]])
    np.testing.assert_array_equal(alone_obs[:, 0], obs[:, k])
    np.testing.assert_array_equal(alone_poses[:, 0], poses[:, k])


def test_different_seeds_different_data(env_a, robot7) -> None:
    sides = np.arange(10) % 2
    a_obs, a_poses = run_episode(env_a, robot7, sides, make_rngs(0, 10))
    b_obs, b_poses = run_episode(env_a, robot7, sides, make_rngs(1, 10))
    assert not np.allclose(a_obs, b_obs)
    assert not np.allclose(a_poses[0], b_poses[0])  # start jitter differs too
    # and within a batch, robots do not share a stream
    assert not np.allclose(a_poses[:, 0], a_poses[:, 2])


# --- geometry and task rules ---------------------------------------------------------------


def test_env_b_main_corridor_is_twice_env_a(geometry_a, geometry_b) -> None:
    a, b = geometry_a.env, geometry_b.env
    assert b.junction_y == 2 * a.junction_y
    # the same outline, with everything from the junction up shifted by A's corridor length
    shift = np.where(geometry_a.starts[:, 1] >= a.junction_y, a.junction_y, 0.0)
    np.testing.assert_array_equal(geometry_b.starts[:, 0], geometry_a.starts[:, 0])
    np.testing.assert_array_equal(geometry_b.starts[:, 1], geometry_a.starts[:, 1] + shift)
    assert (b.warmup_steps, b.horizon) == (20, 46) and (a.warmup_steps, a.horizon) == (20, 38)


def test_corridor_scale_sets_any_corridor_length(env_a) -> None:
    g = MazeGeometry.from_config(replace(env_a, corridor_scale=3.5))
    assert g.env.junction_y == 3.5 * env_a.corridor_length
    top = g.env.junction_y + g.env.arm_width
    assert g.starts[:, 1].max() == top


def test_classification_of_hand_picked_points(geometry_a, geometry_b) -> None:
    pts = np.array(
        [
            [100.0, 200.0],  # left arm
            [299.9, 160.0],  # just past the left wall line
            [300.0, 200.0],  # on the line: not x < 300
            [350.0, 200.0],  # junction
            [400.1, 240.0],  # right arm
            [600.0, 200.0],  # right arm, at the goal
            [350.0, 50.0],  # main corridor
            [100.0, 100.0],  # below the left arm (outside the maze)
            [100.0, 260.0],  # above the left arm
        ]
    )
    expected = [LEFT, LEFT, NEITHER, NEITHER, RIGHT, RIGHT, NEITHER, NEITHER, NEITHER]
    np.testing.assert_array_equal(geometry_a.classify(pts), expected)
    # in env B the arms are one corridor length (A's) higher
    np.testing.assert_array_equal(
        geometry_b.classify(np.array([[100.0, 200.0], [100.0, 350.0], [600.0, 350.0]])),
        [NEITHER, LEFT, RIGHT],
    )


def test_reversing_into_a_wall_steps_away_from_it(geometry_a, robot7) -> None:
    from tmaze.sim.robot import move

    y = robot7.radius + 1.0  # 1 d.u. of free space behind a robot facing up (+y)
    poses = np.array([[350.0, y, 90.0]])
    new, collided = move(geometry_a, robot7, poses, np.array([[0.0, -2.0]]))
    assert collided[0]
    assert new[0, 1] > y  # stepped back away from the bottom wall it backed into


@pytest.mark.parametrize("env_name", ["A", "B"])
def test_compiled_ray_caster_gives_the_numpy_casters_bits(env_name, env_a, env_b) -> None:
    """The C loop (_rays.c) and the numpy one: the same distances and segments, bit for bit,
    on rays from anywhere (inside walls, on segment ends, along walls, parallel to them)."""
    from tmaze.sim import sensors

    if sensors._rays is None:
        pytest.skip("extension not built")
    geometry = MazeGeometry.from_config(env_a if env_name == "A" else env_b)
    rng = np.random.default_rng(7)
    c = geometry.columns
    ends = np.column_stack([c.ax[:, 0], c.ay[:, 0]])
    origins = np.concatenate(
        [
            rng.uniform(-60, 460, (250, 2)),
            ends,
            ends + np.column_stack([c.ex, c.ey]),
            [[np.nan, 50.0], [350.0, np.inf], [-np.inf, np.nan]],  # a broken pose hits nothing
        ]
    )
    angles = rng.uniform(-2 * np.pi, 2 * np.pi, (9, len(origins)))
    angles[0] = 0.0  # along the horizontal walls
    angles[1] = np.pi / 2  # along the vertical ones
    angles[2] = np.arctan2(c.ey[0, 0], c.ex[0, 0])  # parallel to segment 0
    for max_length in (0.0, 35.0, 1e4):
        compiled = sensors._nearest_hits_compiled(geometry, origins, angles, max_length)
        reference = sensors._nearest_hits_numpy(geometry, origins, angles, max_length)
        np.testing.assert_array_equal(compiled[0].view(np.uint64), reference[0].view(np.uint64))
        np.testing.assert_array_equal(compiled[1], reference[1])
        assert compiled[1].dtype == reference[1].dtype


def test_compiled_ray_caster_refuses_wrong_buffers(geometry_a) -> None:
    from tmaze.sim import sensors

    if sensors._rays is None:
        pytest.skip("extension not built")
    c = geometry_a.columns
    o, d = np.zeros(4), np.zeros((3, 4))
    args = [c.ax, c.ay, c.ex, c.ey, o, o, d, d, 10.0]
    sensors._rays.nearest_hits(*args, np.empty((3, 4)), np.empty((3, 4), np.int64))
    with pytest.raises(ValueError, match="segment: must be 12 int64"):
        sensors._rays.nearest_hits(*args, np.empty((3, 4)), np.empty((3, 4)))
    with pytest.raises(ValueError, match="distance: must be 12 float64"):
        sensors._rays.nearest_hits(*args, np.empty((3, 5)), np.empty((3, 4), np.int64))
    with pytest.raises(ValueError, match="distance: must be 12 float64"):
        sensors._rays.nearest_hits(*args, np.empty((3, 4), np.int64), np.empty((3, 4), np.int64))
    # every 8-byte input that is not float64 is refused, not read as doubles
    for i, name in enumerate(["ax", "ay", "ex", "ey", "ox", "oy", "dx", "dy"]):
        for wrong in (np.int64, np.uint64, np.complex64):
            bad = list(args)
            bad[i] = np.asarray(args[i]).astype(wrong)
            with pytest.raises(ValueError, match=f"{name}: must be"):
                sensors._rays.nearest_hits(*bad, np.empty((3, 4)), np.empty((3, 4), np.int64))
    with pytest.raises(ValueError, match="oy: must be 4 float64"):  # B is ox's size
        sensors._rays.nearest_hits(*args[:4], o, o[:3], d, d, 10.0, d, d.astype(np.int64))
    with pytest.raises(ValueError, match="dx of R"):
        sensors._rays.nearest_hits(*args[:6], np.zeros(5), np.zeros(5), 10.0, o, o)


def test_compiled_ray_caster_refuses_what_would_take_it_out_of_bounds(geometry_a) -> None:
    """Defence in depth, as for the sparse kernel: whatever its caller checked, _rays.c never
    reads or writes outside a buffer -- a bad argument is an exception, never a crash."""
    from tmaze.sim import sensors

    if sensors._rays is None:
        pytest.skip("extension not built")
    nearest_hits = sensors._rays.nearest_hits
    c = geometry_a.columns
    o, d = np.zeros(4), np.zeros((3, 4))
    segs = [c.ax, c.ay, c.ex, c.ey]

    def call(*inputs, distance=None, segment=None):
        distance = np.empty((3, 4)) if distance is None else distance
        segment = np.empty((3, 4), np.int64) if segment is None else segment
        nearest_hits(*inputs[:8], 10.0, distance, segment)

    with pytest.raises(ValueError, match="S >= 1 segments"):
        call(*[np.zeros(0)] * 4, o, o, d, d)
    with pytest.raises(ValueError, match="B >= 1 robots"):
        call(*segs, np.zeros(0), np.zeros(0), d, d)
    with pytest.raises(ValueError, match="contiguous"):  # a strided view is refused, not walked
        call(*segs, np.zeros(8)[::2], o, d, d)
    with pytest.raises(ValueError, match="contiguous"):
        call(*segs, o, o, d, d, distance=np.empty((4, 3)).T)
    with pytest.raises(ValueError, match="ey: must be"):  # every segment array has S values
        call(*segs[:3], c.ey[:-1], o, o, d, d)
    read_only = np.empty((3, 4))
    read_only.flags.writeable = False
    with pytest.raises(ValueError, match=r"writable|read-only"):
        call(*segs, o, o, d, d, distance=read_only)
    # the loop's pointers are restrict: an output sharing memory with any other argument is
    # refused (here, and through views of the same bytes under another dtype)
    dx, dy = np.zeros((3, 4)), np.zeros((3, 4))
    with pytest.raises(ValueError, match="distance: must share no memory with dx"):
        call(*segs, o, o, dx, dy, distance=dx)
    with pytest.raises(ValueError, match="segment: must share no memory with dy"):
        call(*segs, o, o, dx, dy, segment=dy.view(np.int64))
    distance = np.empty((3, 4))
    with pytest.raises(ValueError, match="distance: must share no memory with segment"):
        call(*segs, o, o, dx, dy, distance=distance, segment=distance.view(np.int64))
    origins = np.zeros(16)  # ox its first 4 values, segment 12 from its fourth on
    with pytest.raises(ValueError, match="segment: must share no memory with ox"):
        call(*segs, origins[:4], o, dx, dy, segment=origins[3:15].view(np.int64))
    both = np.empty((2, 12))  # one buffer, the two outputs its two halves: no shared byte
    call(*segs, o, o, dx, dy, distance=both[0], segment=both[1].view(np.int64))
    assert np.all(both[0] == np.inf) and np.all(both[1].view(np.int64) == -1)
