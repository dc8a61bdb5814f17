"""Difficulty statistics on hand-built episodes whose cue and turn steps are known."""

from __future__ import annotations

import numpy as np
import pytest

from tmaze.difficulty import (
    DIFFICULTY_KEYS,
    TURN_HEADING_THRESHOLD_DEG,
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


def test_turn_start_is_the_last_straight_step_of_a_robot_that_turned() -> None:
    h = headings([3, None, 0])
    h[1, 5] = 90.0 + TURN_HEADING_THRESHOLD_DEG  # within the threshold: still straight
    h[1, -1] = 90.0 - TURN_HEADING_THRESHOLD_DEG - 1  # turned only at the very end
    np.testing.assert_array_equal(turn_start_step(h), [3, HORIZON - 1, 0])
    # a robot that never goes straight, or ends straight, has no turn start
    never = np.full((2, HORIZON + 1), 180.0)
    never[1] = 90.0
    assert np.isnan(turn_start_step(never)).all()
    # headings wrap: -270 deg is straight up
    wrapped = headings([2]) - 360.0
    np.testing.assert_array_equal(turn_start_step(wrapped), [2])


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
