"""The figures of :mod:`tmaze.report`: what a reader sees in them, not how they look."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.conftest import load_env
from tmaze.report import _stacked_traces, plot_episode, plot_final_positions
from tmaze.sim.geometry import MazeGeometry


def test_stacked_traces_give_each_reading_its_own_band_and_scale() -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    steps = np.arange(40)
    traces = np.column_stack(
        [
            0.5 + 0.4 * np.sin(steps / 5),  # a wide range
            0.66 + 0.01 * np.cos(steps),  # a range of 0.02: drawn at least 0.1 high
            np.full(40, 0.3),  # flat
        ]
    )
    ax = Figure().add_subplot()
    _stacked_traces(ax, traces, "d", "tab:blue")
    (lines,) = [
        c
        for c in ax.collections
        if isinstance(c, LineCollection) and c.get_segments()[0].shape[0] == 40
    ]
    segments = lines.get_segments()
    assert len(segments) == 3
    for i, seg in enumerate(segments):
        band = 2 - i  # the first reading on top
        np.testing.assert_array_equal(seg[:, 0], steps)
        assert band + 0.1 <= seg[:, 1].min() and seg[:, 1].max() <= band + 0.9
        # each on its own scale: the same shape as the reading, only shifted and stretched
        if np.ptp(traces[:, i]) > 0:
            np.testing.assert_allclose(np.corrcoef(seg[:, 1], traces[:, i])[0, 1], 1.0)
    # the wide trace spans most of its band, the narrow one is not blown up to fill its own
    assert np.ptp(segments[0][:, 1]) > 0.6
    assert 0.05 < np.ptp(segments[1][:, 1]) < 0.2
    assert np.ptp(segments[2][:, 1]) == 0 and segments[2][0, 1] == 0.5
    assert ax.get_ylim() == (0, 3)
    texts = [t.get_text() for t in ax.texts]
    assert {"d0", "d1", "d2"} <= set(texts)
    # the ends of each range, as the readings' values
    for value in ("0.10", "0.90", "0.65", "0.67", "0.30"):
        assert value in texts, value


def test_episode_and_final_positions_figures_are_written(tmp_path: Path) -> None:
    from PIL import Image

    geometry = MazeGeometry.from_config(load_env("B"))
    rng = np.random.default_rng(0)
    steps, n = 30, 7
    path = plot_episode(
        geometry,
        n,
        5,
        rng.uniform(size=(steps, 2 * n)),
        rng.normal(size=(steps, 2)),
        np.tile([350.0, 40.0, 90.0], (steps + 1, 1)),
        0,
        tmp_path / "episode.png",
        "seven sensors",
        reference_commands=rng.normal(size=(steps, 2)),
        reference_trajectory=np.tile([345.0, 40.0, 90.0], (steps + 1, 1)),
        marks={"cue lost": 3, "turn starts": 12},
    )
    with Image.open(path) as image:
        assert image.size == (1650, 715)
    final = plot_final_positions(
        geometry,
        rng.uniform([50, 300], [650, 400], size=(20, 2)),
        np.arange(20) % 2,
        tmp_path / "final.png",
        "final positions",
    )
    with Image.open(final) as image:
        assert image.size == (770, 605)


def _cell_of(success: np.ndarray, sees: np.ndarray, warmup: int) -> dict:
    """A table cell of hand-built episodes (sign side alternating), as cell_summary makes it."""
    from tmaze.difficulty import difficulty_stats
    from tmaze.report import wilson_interval

    n = success.size
    headings = np.full((n, sees.shape[1] - warmup + 1), 90.0)
    stats = difficulty_stats(
        sees,
        headings,
        warmup,
        np.zeros_like(sees),
        np.full(n, np.nan),
        success=success,
        ends_at_goal=success,
    )
    k = int(success.sum())
    return {
        "env": "A",
        "sensors": 7,
        "noise": 0.01,
        "overall": k / n,
        "overall_ci": wilson_interval(k, n),
        "n_left": (n + 1) // 2,
        "n_right": n // 2,
        "difficulty": stats,
    }


def test_cue_split_table_shows_each_group_with_its_count() -> None:
    from tmaze.report import cue_split_markdown

    warmup, T = 3, 8
    sees = np.zeros((10, T), bool)
    sees[:4, 1] = True  # 4 episodes see the sign during the warm-up ...
    sees[4:9, warmup + 1] = True  # ... 5 only while driving, 1 never
    success = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 1], bool)
    md = cue_split_markdown([_cell_of(success, sees, warmup)])
    row = md.splitlines()[-1]
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert cols[0] == "A, 7 sensors, 1%"
    assert cols[1].startswith("60% ") and cols[1].endswith("(10)")
    assert cols[2].startswith("100% ") and cols[2].endswith("(4)")
    assert cols[3].startswith("20% ") and cols[3].endswith("(5)")
    assert cols[4].startswith("100% ") and cols[4].endswith("(1)")
    # an empty group is a dash with its zero count, not a rate of nothing
    md = cue_split_markdown([_cell_of(success[4:9], sees[4:9], warmup)])
    cols = [c.strip() for c in md.splitlines()[-1].strip("|").split("|")]
    assert cols[2] == "– (0)" and cols[4] == "– (0)"
