"""Tables and figures: the paper's Tables I–II and Figs. 4–7, for datasets and test results.

Figures use matplotlib's object API (``matplotlib.figure.Figure``), so no display or pyplot
state is involved and every function writes one PNG. matplotlib is imported by the first
figure, not with this module (it costs ~0.5 s and the tables need none of it), and layouts
are fixed margins rather than constrained layout (which lays out every axis twice).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tmaze.difficulty import CUE_GROUPS
from tmaze.sim.geometry import LEFT, MazeGeometry


def _figure(width: float, height: float, **margins: float):
    """A fresh ``matplotlib.figure.Figure`` of ``width`` x ``height`` inches; ``margins``
    (left, right, bottom, top, wspace, hspace) as fractions, like ``subplots_adjust``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(**margins)
    return fig


def _save(fig, path: Path) -> Path:
    """Write ``fig`` as a 110-dpi PNG, deflated at level 1: ~10 % of a one-axes figure's time
    less than matplotlib's default (6), for files 5-20 % larger."""
    fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})
    return path


SIDE_COLOURS = ("tab:orange", "tab:green")  # left goal, right goal
SIDE_MARKERS = ("*", "o")  # the paper's Figs. 6-7: asterisk left goal, circle right goal


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (default 95 %).

    Parameters
    ----------
    successes, n : int
        Successes out of ``n`` trials.
    z : float
        Standard-normal quantile of the two-sided level.

    Returns
    -------
    (low, high) : tuple of float, within [0, 1]
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def draw_maze(ax, geometry: MazeGeometry, sign_side: int | None = None) -> None:
    """Draw the maze walls (blue) and, if ``sign_side`` is given, that side's sign (red)."""
    from matplotlib.collections import LineCollection
    from matplotlib.ticker import MultipleLocator

    sign = np.zeros(geometry.n_segments, bool)
    if sign_side is not None:
        sign = np.asarray(geometry.is_sign[sign_side], bool)
    # one collection, not a line per wall: each artist costs its share of every draw
    walls = LineCollection(
        np.stack([geometry.starts, geometry.ends], axis=1),
        colors=np.where(sign, "red", "tab:blue"),
        linewidths=np.where(sign, 4.0, 1.5),
        capstyle="projecting",
    )
    ax.add_collection(walls)
    ax.autoscale_view()
    e = geometry.env
    ax.axvline(e.corridor_left_x, color="grey", lw=0.5, ls=":")
    ax.axvline(e.corridor_right_x, color="grey", lw=0.5, ls=":")
    ax.set_aspect("equal")
    # a tick every 100 d.u. rather than matplotlib's every 50 on short axes: each tick (its
    # lines and label) costs 1-2 ms to make and draw, a third of a maze figure's drawing
    ax.xaxis.set_major_locator(MultipleLocator(100))
    ax.yaxis.set_major_locator(MultipleLocator(100))
    ax.set_xlabel("x [d.u.]")
    ax.set_ylabel("y [d.u.]")


def plot_trajectories(
    geometry: MazeGeometry,
    trajectories: np.ndarray,
    sign_side: np.ndarray,
    path: Path,
    title: str,
) -> Path:
    """All trajectories in the maze, coloured by goal side.

    Parameters
    ----------
    trajectories : ndarray, shape (N, T, >= 2)
        Positions [d.u.] of each episode.
    sign_side : ndarray of int, shape (N,)
    """
    fig = _figure(7, 5.5, left=0.11, right=0.97, bottom=0.1, top=0.93)
    ax = fig.add_subplot()
    draw_maze(ax, geometry)
    for traj, side in zip(trajectories, sign_side, strict=True):
        ax.plot(traj[:, 0], traj[:, 1], color=SIDE_COLOURS[side], lw=0.7, alpha=0.6)
    for side, label in ((0, "sign left"), (1, "sign right")):
        ax.plot([], [], color=SIDE_COLOURS[side], label=label)
    ax.legend(loc="lower right")
    ax.set_title(title)
    return _save(fig, path)


#: Sensor positions up to which the episode figure draws one trace per reading; beyond,
#: each column of readings is one image (thousands of traces are unreadable and slow).
MAX_SENSOR_TRACES = 16


def plot_episode(
    geometry: MazeGeometry,
    n_sensors: int,
    warmup: int,
    inputs: np.ndarray,
    commands: np.ndarray,
    trajectory: np.ndarray,
    sign_side: int,
    path: Path,
    title: str,
    reference_commands: np.ndarray | None = None,
    reference_trajectory: np.ndarray | None = None,
    marks: dict[str, int] | None = None,
    label: str = "controller",
) -> Path:
    """One episode in the paper's Fig. 4 layout: trajectory, sensor traces, actuator traces.

    Parameters
    ----------
    inputs : ndarray, shape (T, 2 n)
        Sensor readings (distances then colours); only the post-warm-up part is drawn.
    commands : ndarray, shape (T, 2)
        Turn [deg] and speed [d.u.] given by the controller.
    trajectory : ndarray, shape (T + 1, >= 2) or (T, >= 2)
    reference_commands, reference_trajectory : optional
        The demonstrator's commands and path, drawn dashed.
    marks : dict, optional
        Named driving steps (e.g. ``{"cue lost": 9, "turn starts": 14}``) circled on the path
        and drawn as vertical lines on the traces (the paper's Fig. 5).
    """
    fig = _figure(15, 6.5, left=0.05, right=0.99, bottom=0.08, top=0.95, wspace=0.3, hspace=0.15)
    grid = fig.add_gridspec(2, 4, width_ratios=[1.4, 0.8, 0.8, 1])
    ax = fig.add_subplot(grid[:, 0])
    draw_maze(ax, geometry, sign_side)
    drive = trajectory[warmup:]
    ax.plot(drive[:, 0], drive[:, 1], "-o", color="k", ms=2.5, lw=1, label=label)
    if reference_trajectory is not None:
        ref = reference_trajectory[warmup:]
        ax.plot(ref[:, 0], ref[:, 1], "--s", color="tab:purple", ms=2, lw=0.8, label="demonstrator")
    for name, step in (marks or {}).items():
        if 0 <= step < len(drive):
            ax.plot(*drive[step, :2], "o", mfc="none", mec="tab:red", ms=12, mew=2)
            ax.annotate(
                f"{name} (t={step})", drive[step, :2], xytext=(8, 8), textcoords="offset points"
            )
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    steps = np.arange(inputs.shape[0] - warmup)
    columns = (("distance", "d", "tab:blue", "Blues"), ("colour (hue)", "c", "tab:red", "Reds"))
    for col, (name, short, colour, cmap) in enumerate(columns):
        a = fig.add_subplot(grid[:, 1 + col])
        block = inputs[warmup:, col * n_sensors : (col + 1) * n_sensors]
        if n_sensors <= MAX_SENSOR_TRACES:
            _stacked_traces(a, block, short, colour)
        else:  # many sensors: the column of readings is one image, sensor x step
            a.imshow(
                block.T,
                aspect="auto",
                origin="lower",
                vmin=0.0,
                vmax=1.0,
                cmap=cmap,
                extent=(0, len(steps), 0, n_sensors),
            )
            a.set_ylabel("sensor", fontsize=7)
        a.set_title(name, fontsize=8)
        every = range(0, len(steps), 10)
        a.set_xticks(list(every), labels=[str(v) for v in every])
        a.set_xlabel("step")
        if marks:
            a.vlines(
                list(marks.values()), 0, 1, transform=a.get_xaxis_transform(), colors="k", lw=0.5
            )
    for j, (quantity, unit) in enumerate((("turn", "deg"), ("speed", "d.u."))):
        a = fig.add_subplot(grid[j, 3])
        a.plot(steps, commands[warmup:, j], lw=1.2, color="k", label=label)
        if reference_commands is not None:
            ref = reference_commands[warmup:, j]
            a.plot(np.arange(len(ref)), ref, "--", color="tab:purple", label="demonstrator")
        a.set_ylabel(f"{quantity} [{unit}]")
        a.legend(fontsize=7)
    a.set_xlabel("step")
    return _save(fig, path)


def _stacked_traces(ax, traces: np.ndarray, prefix: str, colour: str) -> None:
    """Draw each column of ``traces`` (shape (T, n), readings in [0, 1]) in a band of its own
    in ``ax``, the first on top, each on its own scale so that small changes stay visible:
    its range plus a margin (at least 0.05) fills the middle 80 % of the band, and the
    range's ends are written left of the band beside its label (``prefix`` and the index).

    One axes with a band per reading rather than an axes per reading: the axes' ticks, spines
    and labels were most of the episode figure's drawing time.
    """
    from matplotlib.collections import LineCollection

    n = traces.shape[1]
    lo, hi = np.min(traces, axis=0), np.max(traces, axis=0)
    pad = np.maximum(0.05, 0.15 * (hi - lo))
    bottom, top = np.maximum(-0.02, lo - pad), np.minimum(1.02, hi + pad)
    band = n - 1 - np.arange(n)  # the band of each reading, 0 at the bottom

    def height(value: np.ndarray, i: slice | int = slice(None)) -> np.ndarray:
        return band[i] + 0.1 + 0.8 * (value - bottom[i]) / (top[i] - bottom[i])

    steps = np.broadcast_to(np.arange(traces.shape[0]), (n, traces.shape[0]))
    ax.add_collection(
        LineCollection(np.stack([steps, height(traces).T], axis=-1), colors=colour, lw=1)
    )
    ax.hlines(np.arange(1, n), 0, 1, transform=ax.get_yaxis_transform(), colors="0.6", lw=0.5)
    ax.set_xlim(-0.5, traces.shape[0] - 0.5)
    ax.set_ylim(0, n)
    ax.set_yticks([])
    text = {"transform": ax.get_yaxis_transform(), "ha": "right", "va": "center"}
    for i in range(n):
        ax.text(-0.13, band[i] + 0.5, f"{prefix}{i}", fontsize=7, **text)
        for value in sorted({round(float(lo[i]), 2), round(float(hi[i]), 2)}):
            ax.text(-0.01, height(value, i), f"{value:.2f}", fontsize=6, **text)


def plot_final_positions(
    geometry: MazeGeometry, final_xy: np.ndarray, sign_side: np.ndarray, path: Path, title: str
) -> Path:
    """Final positions of all runs, marker by goal side (the paper's Figs. 6 and 7).

    Parameters
    ----------
    final_xy : ndarray, shape (N, 2)  [d.u.]
    sign_side : ndarray of int, shape (N,)
    """
    fig = _figure(7, 5.5, left=0.11, right=0.97, bottom=0.1, top=0.93)
    ax = fig.add_subplot()
    draw_maze(ax, geometry)
    for side, label in ((LEFT, "left goal"), (1 - LEFT, "right goal")):
        pts = final_xy[sign_side == side]
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            marker=SIDE_MARKERS[side],
            s=30 if side == LEFT else 18,
            facecolors=SIDE_COLOURS[side] if side == LEFT else "none",
            edgecolors=SIDE_COLOURS[side],
            label=f"{label} ({len(pts)})",
            alpha=0.8,
        )
    ax.legend(loc="lower right")
    ax.set_title(title)
    return _save(fig, path)


#: The paper's numbers of its tables, by test sensor noise (Table I: 1 %, Table II: 5 %).
TABLE_NUMBERS = {0.01: "I", 0.05: "II"}

#: The sides of a table entry (the paper's columns) and of a cell's pooled row.
ENTRY_SIDES = ("left", "right")
ALL_SIDES = "all"

#: Columns of :func:`table_entries` rows (``tables.csv``), in order: the entry, its success
#: fraction with 95 % Wilson interval and number of runs, the paper's value (empty outside
#: its cells), and, on a cell's ``all`` row, its success by how the cue was received
#: (:data:`tmaze.difficulty.CUE_GROUPS`: ``n_cue_<group>`` runs, ``success_cue_<group>``).
SPLIT_COLUMNS = tuple(f"{what}_cue_{g}" for g in CUE_GROUPS for what in ("n", "success"))
ENTRY_COLUMNS = (
    "env",
    "sensors",
    "noise",
    "side",
    "success",
    "ci_low",
    "ci_high",
    "n_runs",
    "paper",
    *SPLIT_COLUMNS,
)


def table_number(noise: float) -> str:
    """The paper's table number of a test sensor noise (``I``, ``II``), else ``(<noise>)``."""
    return TABLE_NUMBERS.get(round(noise, 4), f"({noise:g})")


def _cell_order(cell: dict) -> tuple:
    return cell["env"], cell["sensors"], cell["noise"]


def table_entries(cells: Sequence[dict]) -> list[dict]:
    """Every table entry of ``cells`` (``tables.json``'s cells) as one flat row: the one
    source of the Markdown, CSV and LaTeX tables.

    Returns
    -------
    list of dict
        Keys :data:`ENTRY_COLUMNS`; per cell (ordered by env, sensors, noise) a row per goal
        side (``left``, ``right``: the paper's entries) and one ``all`` row (the cell's runs
        pooled). Values are the cell's own (not rounded); ``paper`` is None outside the
        paper's cells and on ``all`` rows; the ``*_cue_*`` columns, which ``tables.json``
        holds per cell and not per side, are filled on ``all`` rows only (None elsewhere,
        and where a cell has no such statistic).
    """
    rows = []
    for cell in sorted(cells, key=_cell_order):
        base = {"env": cell["env"], "sensors": cell["sensors"], "noise": cell["noise"]}
        none = dict.fromkeys(SPLIT_COLUMNS)
        for side in ENTRY_SIDES:
            low, high = cell[f"{side}_ci"]
            rows.append(
                {
                    **base,
                    **none,
                    "side": side,
                    "success": cell[side],
                    "ci_low": low,
                    "ci_high": high,
                    "n_runs": cell[f"n_{side}"],
                    "paper": cell.get(f"paper_{side}"),
                }
            )
        low, high = cell["overall_ci"]
        split = {k: cell.get("difficulty", {}).get(k) for k in SPLIT_COLUMNS}
        rows.append(
            {
                **base,
                "side": ALL_SIDES,
                "success": cell["overall"],
                "ci_low": low,
                "ci_high": high,
                "n_runs": cell["n_left"] + cell["n_right"],
                "paper": None,
                **split,
            }
        )
    return rows


def percent(fraction: float) -> str:
    """A success fraction as the tables print it: whole percent, e.g. ``72%``."""
    return f"{fraction:.0%}"


def _entry_texts(row: dict) -> tuple[str, str, str | None]:
    """An entry's success, its interval and the paper's value as the tables print them:
    ``("75%", "[30%, 95%]", "58%")`` (the paper's None outside its cells)."""
    paper = row["paper"]
    return (
        percent(row["success"]),
        f"[{percent(row['ci_low'])}, {percent(row['ci_high'])}]",
        percent(paper) if paper is not None else None,
    )


def _table_grid(
    cells: Sequence[dict], noise: float
) -> tuple[list[int], list[tuple[str, list[tuple[str, str, str | None] | None]]]]:
    """One of the paper's tables: its sensor counts (column groups) and, per env (rows), the
    texts of its entries (:func:`_entry_texts`), sensors x (left, right); None where the
    table has no such cell."""
    rows = [
        r
        for r in table_entries(cells)
        if r["side"] in ENTRY_SIDES and math.isclose(r["noise"], noise)
    ]
    sensors = sorted({r["sensors"] for r in rows})
    entries: dict[tuple, dict] = {}
    for r in rows:  # the first of cells that repeat one (env, sensors, noise)
        entries.setdefault((r["env"], r["sensors"], r["side"]), r)
    grid = []
    for env in sorted({r["env"] for r in rows}):
        keys = [(env, s, side) for s in sensors for side in ENTRY_SIDES]
        grid.append((env, [_entry_texts(entries[k]) if k in entries else None for k in keys]))
    return sensors, grid


def table_markdown(cells: Sequence[dict], noise: float, number: str) -> str:
    """One of the paper's tables: rows env, columns sensors × goal side.

    Every entry shows our success rate, its 95 % Wilson interval and the paper's value.
    """
    sensors, grid = _table_grid(cells, noise)
    head = "| env | " + " | ".join(f"{s} sensors {g}" for s in sensors for g in ("L", "R")) + " |"
    rule = "|---|" + "---|" * (2 * len(sensors))
    lines = [
        f"**Table {number}: % correct trajectories, {percent(noise)} sensor noise**",
        "",
        head,
        rule,
    ]
    for env, texts in grid:
        row = [f"| {env} |"]
        for entry in texts:
            if entry is None:
                row.append(" – |")
                continue
            success, interval, paper = entry
            ref = f" (paper {paper})" if paper is not None else ""
            row.append(f" **{success}** {interval}{ref} |")
        lines.append("".join(row))
    return "\n".join(lines)


def _csv_value(value: object) -> str:
    """A value of :func:`table_entries` as ``tables.csv`` writes it: numbers as JSON writes
    them (the shortest text that reads back to the same float, so the CSV holds exactly
    ``tables.json``'s numbers; NaN as ``NaN``), None as an empty field."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    return json.dumps(value)


def write_table_csv(cells: Sequence[dict], path: Path) -> Path:
    """``tables.csv``: a header of :data:`ENTRY_COLUMNS`, then the rows of
    :func:`table_entries` (comma-separated, ``\\n`` line ends)."""
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(ENTRY_COLUMNS)
        for row in table_entries(cells):
            writer.writerow([_csv_value(row[k]) for k in ENTRY_COLUMNS])
    return path


#: LaTeX's special characters and what stands for each in text mode.
_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def latex_escape(text: str) -> str:
    """``text`` as LaTeX text-mode source that prints it (``50%`` -> ``50\\%``)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))


def table_latex(cells: Sequence[dict], noise: float, number: str) -> str:
    """One of the paper's tables as a booktabs ``table`` (``\\usepackage{booktabs}``), laid
    out as the paper's: a column pair (Left, Right) per sensor count, a row per environment;
    each entry our success, its 95 % Wilson interval and, in parentheses, the paper's."""
    sensors, grid = _table_grid(cells, noise)
    groups = " & ".join(
        rf"\multicolumn{{2}}{{c}}{{{latex_escape(f'{s} sensors')}}}" for s in sensors
    )
    rules = " ".join(rf"\cmidrule(lr){{{2 + 2 * i}-{3 + 2 * i}}}" for i in range(len(sensors)))
    caption = (
        f"Percentage of correct trajectories for {percent(noise)} noise on sensors "
        "(ours [95% Wilson interval] (paper))"
    )
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{latex_escape(caption)}}}",
        rf"\label{{tab:success-{latex_escape(number)}}}",
        rf"\begin{{tabular}}{{l{'cc' * len(sensors)}}}",
        r"\toprule",
        rf" & {groups} \\",
        rules,
        " & " + " & ".join("Left & Right" for _ in sensors) + r" \\",
        r"\midrule",
    ]
    for env, texts in grid:
        row = [latex_escape(f"Environment {env}")]
        for entry in texts:
            if entry is None:
                row.append("--")
                continue
            success, interval, paper = entry
            ref = f" ({paper})" if paper is not None else ""
            row.append(latex_escape(f"{success} {interval}{ref}"))
        lines.append(" & ".join(row) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines)


def _difficulty_row(label: str, d: dict) -> str:
    def num(key: str, fmt: str = "{:.1f}") -> str:
        v = d.get(key)
        return "–" if v is None or not math.isfinite(v) else fmt.format(v)

    return (
        f"| {label} | {num('cue_warmup_rate', '{:.0%}')} | {num('cue_first_mean')} / "
        f"{num('cue_last_mean')} | {num('turn_start_mean')} | {num('gap_mean')} ± "
        f"{num('gap_sd')} | {num('path_steps_mean')} ± {num('path_steps_sd')} | "
        f"{num('collision_before_goal_rate', '{:.0%}')} | {num('collision_rate', '{:.0%}')} | "
        f"{num('goal_arm_left_rate', '{:.0%}')} |"
    )


def difficulty_markdown(cells: Sequence[dict]) -> str:
    """How hard each cell's world was (:mod:`tmaze.difficulty`): for each env and robot the
    expert's demonstrations (every controller's, pooled), then each test noise level.

    Driving steps count from the start of the drive (0); the gap is turn start minus the last
    sight of the sign, over the correct demonstrations and the successful test runs.
    """
    lines = [
        "**Task difficulty** (driving steps; demos = the expert's training runs, "
        "test = closed-loop runs, gap over the successful ones)",
        "",
        "| episodes | sign in view in warm-up | first / last sight of the sign | turn start "
        "| cue-to-turn gap | path to goal | collided before the goal | collided at all "
        "| reached the goal, then left its arm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    seen = set()
    for cell in sorted(cells, key=_cell_order):
        pair = (cell["env"], cell["sensors"])
        if pair not in seen and "demos" in cell:
            seen.add(pair)
            demo = {
                k.removeprefix("difficulty."): v
                for k, v in cell["demos"].items()
                if k.startswith("difficulty.")
            }
            label = f"{pair[0]}, {pair[1]} sensors, demos"
            if "demos_total" in cell["demos"]:
                per, total = cell["demos"]["demos_per_reservoir"], cell["demos"]["demos_total"]
                label += f" ({total}: {per} per reservoir)"
            lines.append(_difficulty_row(label, demo))
        if "difficulty" in cell:
            label = f"{pair[0]}, {pair[1]} sensors, test {cell['noise']:.0%}"
            lines.append(_difficulty_row(label, cell["difficulty"]))
    return "\n".join(lines)


def cue_split_markdown(cells: Sequence[dict]) -> str:
    """Each cell's success rate split by how its episodes received the cue
    (:data:`tmaze.difficulty.CUE_GROUPS`), with the number of episodes in each group and
    the 95 % Wilson interval: a rate that averages a stand-still exposure with a glimpse
    while driving shows here as two."""
    heads = {
        "warmup": "sign in view during the warm-up",
        "driving": "seen only while driving",
        "never": "never seen",
    }
    lines = [
        "**Success by how the cue was received** (success [95 % interval] (episodes))",
        "",
        "| cell | all | " + " | ".join(heads[g] for g in CUE_GROUPS) + " |",
        "|---|---|" + "---|" * len(CUE_GROUPS),
    ]
    for cell in sorted(cells, key=_cell_order):
        d = cell.get("difficulty", {})
        row = [f"| {cell['env']}, {cell['sensors']} sensors, {cell['noise']:.0%} |"]
        lo, hi = cell["overall_ci"]
        n_all = cell["n_left"] + cell["n_right"]
        row.append(f" {cell['overall']:.0%} [{lo:.0%}, {hi:.0%}] ({n_all}) |")
        for g in CUE_GROUPS:
            n = int(d.get(f"n_cue_{g}", 0) or 0)
            rate = d.get(f"success_cue_{g}")
            if not n or rate is None or not math.isfinite(rate):
                row.append(" – (0) |" if not n else f" – ({n}) |")
                continue
            lo, hi = wilson_interval(round(rate * n), n)
            row.append(f" {rate:.0%} [{lo:.0%}, {hi:.0%}] ({n}) |")
        lines.append("".join(row))
    return "\n".join(lines)
