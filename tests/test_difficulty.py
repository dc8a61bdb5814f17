"""Difficulty statistics on hand-built episodes whose cue and turn steps are known."""

from __future__ import annotations

import numpy as np
import pytest

from tmaze.difficulty import (
    CUE_GROUPS,
    DIFFICULTY_KEYS,
    TURN_HEADING_THRESHOLD_DEG,
    TURNED_HEADING_DEG,
    arm_entry_step,
    collided_before_goal,
    cue_group,
    cue_in_warmup,
    difficulty_stats,
    first_cue_step,
    last_cue_step,
    turn_start_step,
)

WARMUP, HORIZON = 4, 10
T = WARMUP + HORIZON


def sightings(*steps: range | list[int]) -> np.ndarray:
    """Episodes seeing the sign at the given *observation* indices (warm-up included)."""
    out = np.zeros((len(steps), T), dtype=bool)
    for e, idx in enumerate(steps):
        out[e, list(idx)] = True
    return out


def headings(turn_after: list[int | None], turned_deg: float = 60.0) -> np.ndarray:
    """Driving headings (horizon + 1 values): straight up, then turned from ``turn_after + 1``."""
    out = np.full((len(turn_after), HORIZON + 1), 90.0)
    for e, k in enumerate(turn_after):
        if k is not None:
            out[e, k + 1 :] = 90.0 + turned_deg
    return out


def test_cue_steps_count_driving_steps_from_the_start_of_the_drive() -> None:
    # episode 0: seen at driving steps 2..4; 1: only in the warm-up; 2: warm-up through step 1;
    # 3: never
    seen = sightings(range(WARMUP + 2, WARMUP + 5), range(0, WARMUP), range(1, WARMUP + 2), [])
    np.testing.assert_array_equal(cue_in_warmup(seen, WARMUP), [False, True, True, False])
    np.testing.assert_array_equal(first_cue_step(seen, WARMUP), [2, np.nan, 0, np.nan])
    np.testing.assert_array_equal(last_cue_step(seen, WARMUP), [4, -1, 1, np.nan])


def test_turn_start_is_the_last_straight_step_before_the_robot_turns_out() -> None:
    h = headings([3, None, 0])
    h[1, 5] = 90.0 + TURN_HEADING_THRESHOLD_DEG  # within the straight band
    h[1, -1] = 90.0 + TURNED_HEADING_DEG + 1  # turned out only at the very end
    np.testing.assert_array_equal(turn_start_step(h), [3, HORIZON - 1, 0])
    # a wobble beyond the straight band but short of a turn is no turn
    wobble = np.full((1, HORIZON + 1), 90.0)
    wobble[0, 4:] = 90.0 - TURNED_HEADING_DEG
    assert np.isnan(turn_start_step(wobble)).all()
    # a robot that never goes straight, or never turns, has no turn start
    never = np.full((2, HORIZON + 1), 180.0)
    never[1] = 90.0
    assert np.isnan(turn_start_step(never)).all()
    # headings wrap: -270 deg is straight up
    wrapped = headings([2]) - 360.0
    np.testing.assert_array_equal(turn_start_step(wrapped), [2])


def test_turn_start_ignores_what_the_robot_does_after_the_turn() -> None:
    """A controller never shown a stop drives into the arm's end wall; the collisions turn it
    back towards straight up. Its turn still started where it left the corridor."""
    h = headings([4], turned_deg=90.0)  # into the left arm after driving step 4
    h[0, 8:] = [150.0, 120.0, 95.0][: HORIZON + 1 - 8]  # turned back by the end wall
    np.testing.assert_array_equal(turn_start_step(h), [4])
    # ... and straight steps after the turn are not taken for the turn start
    h[0, 9:] = 90.0
    np.testing.assert_array_equal(turn_start_step(h), [4])


def test_difficulty_stats_of_known_episodes() -> None:
    seen = sightings(
        range(WARMUP + 1, WARMUP + 4),  # driving steps 1-3, turn after 8: gap 5
        range(2, WARMUP + 2),  # warm-up and steps 0-1, turn after 6: gap 5
        range(WARMUP + 2, WARMUP + 3),  # step 2 only, turn after 9: gap 7 (masked out)
    )
    h = headings([8, 6, 9])
    collisions = np.zeros((3, T), dtype=bool)
    collisions[0, [WARMUP + 5, WARMUP + 6]] = True
    path = np.array([9.0, np.nan, 12.0])
    stats = difficulty_stats(seen, h, WARMUP, collisions, path, np.array([True, True, False]))
    assert set(stats) == set(DIFFICULTY_KEYS)
    assert stats["cue_warmup_rate"] == pytest.approx(1 / 3)
    assert stats["cue_drive_rate"] == 1.0
    assert stats["cue_first_mean"] == pytest.approx((1 + 0 + 2) / 3)
    assert stats["cue_last_mean"] == pytest.approx((3 + 1 + 2) / 3)
    assert stats["cue_steps_mean"] == pytest.approx((3 + 2 + 1) / 3)
    assert stats["turn_start_mean"] == pytest.approx((8 + 6 + 9) / 3)
    assert stats["gap_mean"] == 5.0 and stats["gap_sd"] == 0.0 and stats["gap_n"] == 2
    assert stats["path_steps_mean"] == pytest.approx(10.5)
    assert stats["path_steps_sd"] == pytest.approx(np.std([9.0, 12.0], ddof=1))
    assert stats["collision_rate"] == pytest.approx(1 / 3)
    assert stats["collisions_mean"] == pytest.approx(2 / 3)
    # without a mask the gap covers every episode that saw the sign and turned
    assert difficulty_stats(seen, h, WARMUP, collisions, path)["gap_mean"] == pytest.approx(17 / 3)


def test_empty_sets_give_nan_not_errors() -> None:
    seen = sightings([], [])
    stats = difficulty_stats(
        seen, headings([None, None]), WARMUP, np.zeros((2, T), bool), np.full(2, np.nan)
    )
    for key in (
        "cue_first_mean",
        "cue_last_mean",
        "turn_start_mean",
        "gap_mean",
        "path_steps_mean",
    ):
        assert np.isnan(stats[key]), key
    assert stats["gap_n"] == 0 and stats["cue_warmup_rate"] == 0.0


def test_cue_group_splits_warmup_driving_and_never() -> None:
    assert CUE_GROUPS == ("warmup", "driving", "never")
    seen = sightings(
        range(0, WARMUP),  # warm-up only
        range(1, WARMUP + 3),  # warm-up and driving
        [WARMUP - 1],  # the last stand-still observation
        [WARMUP],  # driving step 0: the first driving observation
        range(WARMUP + 2, T),  # driving only
        [],  # never
    )
    warmup, driving, never = (CUE_GROUPS.index(g) for g in ("warmup", "driving", "never"))
    np.testing.assert_array_equal(
        cue_group(seen, WARMUP), [warmup, warmup, warmup, driving, driving, never]
    )
    # the same split with no warm-up: everything seen is seen while driving
    np.testing.assert_array_equal(
        cue_group(seen, 0), [driving, driving, driving, driving, driving, never]
    )


def collisions_at(*steps: list[int]) -> np.ndarray:
    """Episodes colliding at the given *driving* steps (collision arrays are (E, T), the step
    ``warmup + k`` is driving move ``k + 1``)."""
    out = np.zeros((len(steps), T), dtype=bool)
    for e, ks in enumerate(steps):
        out[e, [WARMUP + k for k in ks]] = True
    return out


def test_collided_before_goal_counts_up_to_the_step_that_reaches_it() -> None:
    # steps_to_goal = 5: moves 1..5, i.e. driving steps k = 0..4, the last reaching the goal
    collisions = collisions_at([2], [4], [5], [5, 8], [], [HORIZON - 1], [], [0, 4])
    steps_to_goal = np.array([5.0, 5.0, 5.0, 5.0, 5.0, np.nan, np.nan, 1.0])
    np.testing.assert_array_equal(
        collided_before_goal(collisions, WARMUP, steps_to_goal),
        [True, True, False, False, False, True, False, True],
    )
    # a warm-up entry (never set by the simulator) is not a driving step
    warm = np.zeros((2, T), dtype=bool)
    warm[:, WARMUP - 1] = True
    np.testing.assert_array_equal(
        collided_before_goal(warm, WARMUP, np.array([5.0, np.nan])), [False, False]
    )


def test_difficulty_stats_split_success_by_how_the_cue_was_received() -> None:
    #        0        1        2        3        4        5         6
    # cue:   warmup   warmup   driving  driving  driving  never     never
    seen = sightings([1], range(2, WARMUP + 3), [WARMUP], [WARMUP + 3], [WARMUP + 1], [], [])
    h = headings([6, 6, 6, 6, None, 6, None])
    path = np.array([7.0, 8.0, 9.0, 7.0, np.nan, 8.0, np.nan])  # 4 and 6 never reach the goal
    success = np.array([True, False, True, True, False, False, False])
    # 1 reached it and left its arm; 2 stayed in the arm but drove off the goal; 5 as 1
    ends_at_goal = np.array([True, False, False, True, False, False, False])
    # 0 collides on its way (step 3, goal after 7 moves), 2 after arriving (step 9, goal after
    # 9 moves: steps 0..8), 4 and 6 never arrive and collide
    collisions = collisions_at([3], [], [9], [], [2], [], [0])
    stats = difficulty_stats(
        seen, h, WARMUP, collisions, path, success=success, ends_at_goal=ends_at_goal
    )
    assert tuple(stats) == DIFFICULTY_KEYS
    assert (stats["n_cue_warmup"], stats["n_cue_driving"], stats["n_cue_never"]) == (2, 3, 2)
    assert stats["success_cue_warmup"] == pytest.approx(1 / 2)
    assert stats["success_cue_driving"] == pytest.approx(2 / 3)
    assert stats["success_cue_never"] == 0.0
    assert stats["goal_reached_rate"] == pytest.approx(5 / 7)
    assert stats["goal_left_rate"] == pytest.approx(3 / 7)  # 1, 2 and 5
    assert stats["goal_arm_left_rate"] == pytest.approx(2 / 7)  # 1 and 5
    assert stats["collision_before_goal_rate"] == pytest.approx(3 / 7)
    assert stats["collision_rate"] == pytest.approx(4 / 7)
    assert stats["cue_warmup_rate"] == pytest.approx(2 / 7)
    # a collision after arrival counts in collision_rate only
    late = collisions_at([7], [], [], [], [], [], [])
    stats = difficulty_stats(seen, h, WARMUP, late, path, success=success)
    assert stats["collision_rate"] == pytest.approx(1 / 7)
    assert stats["collision_before_goal_rate"] == 0.0


def test_difficulty_stats_without_outcomes_still_count_the_groups() -> None:
    seen = sightings([0], [WARMUP + 1], [WARMUP + 2])
    stats = difficulty_stats(
        seen, headings([5, 5, 5]), WARMUP, np.zeros((3, T), bool), np.array([6.0, 6.0, np.nan])
    )
    assert tuple(stats) == DIFFICULTY_KEYS
    assert (stats["n_cue_warmup"], stats["n_cue_driving"], stats["n_cue_never"]) == (1, 2, 0)
    assert stats["goal_reached_rate"] == pytest.approx(2 / 3)
    for key in (
        "goal_left_rate",
        "goal_arm_left_rate",
        *(f"success_cue_{g}" for g in CUE_GROUPS),
    ):
        assert np.isnan(stats[key]), key
    # with outcomes, an empty group's success rate is NaN, the others are not
    stats = difficulty_stats(
        seen,
        headings([5, 5, 5]),
        WARMUP,
        np.zeros((3, T), bool),
        np.array([6.0, 6.0, np.nan]),
        # 2 ends in its arm short of the goal: a success that never reached the goal
        success=np.array([True, False, True]),
        ends_at_goal=np.array([True, True, False]),
    )
    assert np.isnan(stats["success_cue_never"]) and stats["n_cue_never"] == 0
    assert stats["success_cue_warmup"] == 1.0 and stats["success_cue_driving"] == 0.5
    assert stats["goal_left_rate"] == 0.0
    assert stats["goal_arm_left_rate"] == pytest.approx(1 / 3)


def test_turn_start_at_the_junction_ignores_a_collision_in_the_corridor() -> None:
    """A robot knocked sideways by a collision in the corridor (heading off by more than the
    turn threshold) has not turned at the T-junction: with the step it first entered an arm,
    the turn starts at the last straight step before that entry."""
    h = headings([7], turned_deg=90.0)  # the real turn: into the arm after driving step 7
    h[0, 2:4] = 90.0 + TURNED_HEADING_DEG + 5  # knocked sideways at steps 2-3, then straight
    in_arm = np.zeros((1, HORIZON + 1), bool)
    in_arm[0, 9:] = True
    entry = arm_entry_step(in_arm)
    np.testing.assert_array_equal(entry, [9])
    np.testing.assert_array_equal(turn_start_step(h, entry), [7])
    # by the heading alone the collision would be taken for the turn
    np.testing.assert_array_equal(turn_start_step(h), [1])
    # a robot that never enters an arm has no turn start, however it turns
    assert np.isnan(turn_start_step(h, arm_entry_step(np.zeros_like(in_arm)))).all()
