"""The figures of :mod:`tmaze.report`: what a reader sees in them, not how they look."""

from __future__ import annotations

import csv
import json
import math
import platform
import re
from pathlib import Path

import numpy as np

from tests.conftest import load_env
from tmaze.report import _stacked_traces, plot_episode, plot_final_positions, wilson_interval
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


def _table_cells() -> list[dict]:
    """Eight hand-built cells of the paper's grid (A/B x 3/7 sensors x 1/5 % noise), each
    with its own success counts, plus a cell outside the paper's grid (no published value,
    an env name LaTeX must escape) and one whose driving-only group is empty (NaN rate)."""
    from tmaze.protocol import PAPER_TABLES

    warmup, T = 3, 8
    rng = np.random.default_rng(5)
    cells = []
    grid = [(e, s, x) for e in ("A", "B") for s in (3, 7) for x in (0.01, 0.05)]
    for i, (env, sensors, noise) in enumerate([*grid, ("C_2", 3, 0.01)]):
        n = 10 + i
        success = rng.random(n) < 0.2 + 0.07 * i
        sees = np.zeros((n, T), bool)
        sees[: n // 3, 1] = True
        if i != 3:  # cell 3: nobody sees the sign only while driving
            sees[n // 3 :, warmup + 1] = True
        cell = _cell_of(success, sees, warmup)
        cell.update(env=env, sensors=sensors, noise=noise)
        for side, name in ((0, "left"), (1, "right")):
            k = int(success[side::2].sum())
            m = success[side::2].size
            cell[name], cell[f"n_{name}"], cell[f"{name}_ci"] = k / m, m, wilson_interval(k, m)
        paper = PAPER_TABLES.get((env, sensors, noise), (None, None))
        cell["paper_left"], cell["paper_right"] = paper
        cells.append(cell)
    return cells


def _same(text: str, value: object) -> bool:
    """A CSV field holds exactly ``value`` (None: empty; NaN: NaN; numbers: the same float)."""
    if value is None:
        return text == ""
    if isinstance(value, str):
        return text == value
    if isinstance(value, float) and math.isnan(value):
        return math.isnan(float(text))
    return float(text) == value and type(value)(text) == value


def test_tables_csv_holds_exactly_the_json_numbers_one_row_per_entry(tmp_path: Path) -> None:
    from tmaze.report import ENTRY_COLUMNS
    from tmaze.stages import TABLE_FILES, write_tables

    cells = _table_cells()
    paths = write_tables(cells, tmp_path)
    assert [p.name for p in paths] == list(TABLE_FILES)
    stored = json.loads((tmp_path / "tables.json").read_text())["cells"]
    with open(tmp_path / "tables.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == ENTRY_COLUMNS
        rows = list(reader)
    assert len(rows) == 3 * len(stored)  # left, right and the cell's pooled row
    key = {(r["env"], int(r["sensors"]), float(r["noise"]), r["side"]): r for r in rows}
    assert len(key) == len(rows)
    for cell in stored:
        where = (cell["env"], cell["sensors"], cell["noise"])
        for side in ("left", "right"):
            row = key[(*where, side)]
            low, high = cell[f"{side}_ci"]
            assert _same(row["success"], cell[side]) and _same(row["n_runs"], cell[f"n_{side}"])
            assert _same(row["ci_low"], low) and _same(row["ci_high"], high)
            assert _same(row["paper"], cell[f"paper_{side}"])
            assert all(row[c] == "" for c in ENTRY_COLUMNS if "_cue_" in c)  # per cell only
        row = key[(*where, "all")]
        assert _same(row["success"], cell["overall"]) and row["paper"] == ""
        assert _same(row["n_runs"], cell["n_left"] + cell["n_right"])
        assert (_same(row["ci_low"], cell["overall_ci"][0]), row["ci_high"] != "") == (True, True)
        for c in (c for c in ENTRY_COLUMNS if "_cue_" in c):
            assert _same(row[c], cell["difficulty"][c]), c
    # the cell nobody saw only while driving: a NaN rate of its 0 episodes, as in the JSON
    empty = key[("A", 7, 0.05, "all")]
    assert empty["n_cue_driving"] == "0.0" and empty["success_cue_driving"] == "NaN"
    assert key[("C_2", 3, 0.01, "left")]["paper"] == ""


def _latex_rows(tex: str) -> list[list[str]]:
    """The body rows of the first tabular in ``tex``, split into cells."""
    body = tex.split("\\midrule\n", 1)[1].split("\n\\bottomrule", 1)[0]
    return [re.split(r"(?<!\\)&", line.removesuffix(r"\\")) for line in body.splitlines()]


def test_tables_tex_lays_out_tables_one_and_two_with_the_json_numbers(tmp_path: Path) -> None:
    from tmaze.report import percent
    from tmaze.stages import write_tables

    cells = _table_cells()
    write_tables(cells, tmp_path)
    stored = json.loads((tmp_path / "tables.json").read_text())["cells"]
    tex = (tmp_path / "tables.tex").read_text()
    assert "booktabs" in tex.splitlines()[0]
    tables = tex.split("% Table ")[1:]
    assert [t.split("\n", 1)[0] for t in tables] == ["I", "II"]
    for table, noise in zip(tables, (0.01, 0.05), strict=True):
        for word in (r"\toprule", r"\midrule", r"\bottomrule", r"\cmidrule(lr){2-3}"):
            assert word in table
        assert table.count("{") == table.count("}") - table.count(r"\}") + table.count(r"\{")
        assert rf"for {percent(noise)[:-1]}\% noise on sensors" in table
        assert r"\multicolumn{2}{c}{3 sensors} & \multicolumn{2}{c}{7 sensors}" in table
        rows = _latex_rows(table)
        envs = sorted({c["env"] for c in stored if math.isclose(c["noise"], noise)})
        assert [r[0].strip() for r in rows] == [
            f"Environment {e}".replace("_", r"\_") for e in envs
        ]
        for env, row in zip(envs, rows, strict=True):
            assert len(row) == 1 + 4
            for j, (sensors, side) in enumerate((s, g) for s in (3, 7) for g in ("left", "right")):
                cell = next(
                    (
                        c
                        for c in stored
                        if (c["env"], c["sensors"], c["noise"]) == (env, sensors, noise)
                    ),
                    None,
                )
                text = row[1 + j].strip()
                if cell is None:  # C_2 has no 7-sensor cell
                    assert text == "--"
                    continue
                low, high = cell[f"{side}_ci"]
                want = rf"{percent(cell[side])} [{percent(low)}, {percent(high)}]".replace(
                    "%", r"\%"
                )
                paper = cell[f"paper_{side}"]
                want += rf" ({percent(paper)})".replace("%", r"\%") if paper is not None else ""
                assert text == want
    # the Markdown table prints the same entries
    md = (tmp_path / "tables.md").read_text()
    first = stored[0]
    lo, hi = first["left_ci"]
    assert f"**{percent(first['left'])}** [{percent(lo)}, {percent(hi)}] (paper 58%)" in md


def test_latex_escape_prints_every_special_character() -> None:
    from tmaze.report import latex_escape

    assert latex_escape(r"a_b & 50% $#{x}~^\z") == (
        r"a\_b \& 50\% \$\#\{x\}\textasciitilde{}\textasciicircum{}\textbackslash{}z"
    )


def test_tables_json_records_the_cpu_kind_it_was_measured_on(tmp_path: Path) -> None:
    from tmaze.stages import write_tables

    write_tables(_table_cells()[:2], tmp_path)
    machine = json.loads((tmp_path / "tables.json").read_text())["measured_on"]
    # not the compiled kernel's build: the tables are the same with it and without it
    assert set(machine) == {"cpu", "architecture", "numpy_simd", "blas"}
    assert machine["architecture"] == platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():  # Linux: the model name and SIMD flags the kernel reports
        text = cpuinfo.read_text()
        model = next(ln for ln in text.splitlines() if ln.startswith("model name"))
        assert machine["cpu"] == model.split(":", 1)[1].strip()
        flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "").split()
        if flags:
            assert ("AVX512F" in machine["numpy_simd"]) == ("avx512f" in flags)
            assert ("AVX2" in machine["numpy_simd"]) == ("avx2" in flags)
    blas = {lib[0] for lib in machine["blas"]}
    assert blas and blas <= {"openblas", "mkl", "blis", "flexiblas"}


def test_the_same_cells_give_byte_identical_table_files(tmp_path: Path) -> None:
    from tmaze.stages import TABLE_FILES, write_tables

    write_tables(_table_cells(), tmp_path / "a")
    write_tables(_table_cells(), tmp_path / "b")
    for name in TABLE_FILES:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
