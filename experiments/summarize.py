"""Side-by-side tables of ``paper`` stage runs: the paper | ours (paper protocol) | ours (best).

    python -m pipelines.paper tracking=off seed=0 hydra.run.dir=outputs/report/paper_s0
    python -m pipelines.paper tracking=off seed=0 experiment=best hydra.run.dir=outputs/report/best_s0
    ...                                              (seeds 0, 1, 2)
    python -m experiments.summarize outputs/report   # markdown for README / docs/experiments.md

Reads ``<dir>/{paper,best}_s<seed>/tables.json`` written by the ``paper`` stage and prints the
success tables (each entry: our seed values, the paper's), the mean of 16 per seed, and the
difficulty statistics of the demonstrations and of every cell, averaged over the seeds.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

ORDER = [(e, s, n) for n in (0.01, 0.05) for e in ("A", "B") for s in (3, 7)]
DIFFICULTY = (
    ("cue_warmup_rate", "sign in view in warm-up", "{:.0%}"),
    ("cue_first_mean", "first sight", "{:.1f}"),
    ("cue_last_mean", "last sight", "{:.1f}"),
    ("turn_start_mean", "turn start", "{:.1f}"),
    ("gap_mean", "gap", "{:.1f}"),
    ("gap_sd", "gap sd", "{:.1f}"),
    ("path_steps_mean", "path to goal", "{:.1f}"),
    ("collision_before_goal_rate", "collided before the goal", "{:.0%}"),
    ("collision_rate", "collided at all", "{:.0%}"),
    ("goal_arm_left_rate", "reached the goal, then left its arm", "{:.0%}"),
)
#: How the cue was received (tmaze.difficulty.CUE_GROUPS), as the split table labels it.
CUE_SPLIT = (("warmup", "in view during the warm-up"), ("driving", "seen only while driving"))


def load(root: Path) -> dict[str, dict[int, list[dict]]]:
    """``{experiment: {seed: cells}}`` from ``root/<experiment>_s<seed>/tables.json``."""
    out: dict[str, dict[int, list[dict]]] = {}
    for path in sorted(root.glob("*_s*/tables.json")):
        m = re.fullmatch(r"(.+)_s(\d+)", path.parent.name)
        if m:
            out.setdefault(m[1], {})[int(m[2])] = json.loads(path.read_text())["cells"]
    return out


def cell(cells: list[dict], env: str, sensors: int, noise: float) -> dict:
    return next(
        c
        for c in cells
        if c["env"] == env and c["sensors"] == sensors and abs(c["noise"] - noise) < 1e-9
    )


def success_table(runs: dict[str, dict[int, list[dict]]]) -> str:
    names = list(runs)
    seeds = {n: sorted(runs[n]) for n in names}
    head = "| test noise | env | sensors | side | paper | " + " | ".join(
        f"{n} (seeds {', '.join(map(str, seeds[n]))})" for n in names
    )
    lines = [head + " |", "|---|---|---|---|---|" + "---|" * len(names)]
    for env, sensors, noise in ORDER:
        for side in ("left", "right"):
            any_run = next(iter(runs[names[0]].values()))
            paper = cell(any_run, env, sensors, noise)[f"paper_{side}"]
            vals = []
            for n in names:
                v = [cell(runs[n][s], env, sensors, noise)[side] for s in seeds[n]]
                vals.append(" / ".join(f"{x:.2f}" for x in v))
            lines.append(
                f"| {noise:.0%} | {env} | {sensors} | {side[0].upper()} | {paper:.2f} | "
                + " | ".join(vals)
                + " |"
            )
    means = []
    for n in names:
        m = [np.mean([v for c in runs[n][s] for v in (c["left"], c["right"])]) for s in seeds[n]]
        means.append(" / ".join(f"**{x:.3f}**" for x in m))
    lines.append("| mean of 16 | | | | 0.656 | " + " | ".join(means) + " |")
    return "\n".join(lines)


def difficulty_table(runs: dict[str, dict[int, list[dict]]]) -> str:
    head = "| episodes | " + " | ".join(label for _, label, _ in DIFFICULTY) + " |"
    lines = [
        head,
        "|---|" + "---|" * len(DIFFICULTY),
    ]

    def row(label: str, stats: list[dict]) -> str:
        vals = []
        for key, _, fmt in DIFFICULTY:
            v = np.nanmean([s[key] for s in stats])
            vals.append(fmt.format(v) if np.isfinite(v) else "–")
        return f"| {label} | " + " | ".join(vals) + " |"

    for n, by_seed in runs.items():
        for env in ("A", "B"):
            for sensors in (3, 7):
                demos = [
                    {
                        k.removeprefix("difficulty."): v
                        for k, v in cell(c, env, sensors, 0.01)["demos"].items()
                        if k.startswith("difficulty.")
                    }
                    for c in by_seed.values()
                ]
                lines.append(row(f"{n}: {env}, {sensors} sensors, demos", demos))
                for noise in (0.01, 0.05):
                    stats = [cell(c, env, sensors, noise)["difficulty"] for c in by_seed.values()]
                    lines.append(row(f"{n}: {env}, {sensors} sensors, test {noise:.0%}", stats))
    return "\n".join(lines)


def cue_split_table(runs: dict[str, dict[int, list[dict]]]) -> str:
    """Success of every cell split by how the cue was received, pooled over the seeds:
    success (successes / episodes) per group."""
    names = list(runs)
    head = "| test noise | env | sensors | " + " | ".join(
        f"{n}: {label}" for n in names for _, label in CUE_SPLIT
    )
    lines = [head + " |", "|---|---|---|" + "---|" * (len(names) * len(CUE_SPLIT))]
    for env, sensors, noise in ORDER:
        vals = []
        for n in names:
            for group, _ in CUE_SPLIT:
                k = m = 0.0
                for c in runs[n].values():
                    d = cell(c, env, sensors, noise)["difficulty"]
                    size = d.get(f"n_cue_{group}", 0.0)
                    if size:
                        m += size
                        k += d[f"success_cue_{group}"] * size
                vals.append(f"{k / m:.2f} ({round(k)}/{round(m)})" if m else "– (0)")
        lines.append(f"| {noise:.0%} | {env} | {sensors} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


#: The paper's findings (§III.B) as (label, function of a cell lookup -> value), each compared
#: with the same function of Tables I and II.
def _side_mean(get, env: str, sensors: int, noise: float) -> float:
    c = get(env, sensors, noise)
    return (c["left"] + c["right"]) / 2


FINDINGS = (
    (
        '7 sensors − 3 sensors, env A, left goal, 1 % (paper: "by 37%")',
        lambda get: get("A", 7, 0.01)["left"] - get("A", 3, 0.01)["left"],
    ),
    (
        '7 sensors − 3 sensors, env B, left goal, 1 % (paper: "by 45%")',
        lambda get: get("B", 7, 0.01)["left"] - get("B", 3, 0.01)["left"],
    ),
    *(
        (
            f"5 % − 1 % test noise, {env}{n} (mean of L, R)",
            lambda get, env=env, n=n: _side_mean(get, env, n, 0.05) - _side_mean(get, env, n, 0.01),
        )
        for env in ("A", "B")
        for n in (3, 7)
    ),
    *(
        (
            f"env B − env A, {n} sensors (mean of both sides and noises; B is harder)",
            lambda get, n=n: (
                np.mean([_side_mean(get, "B", n, x) for x in (0.01, 0.05)])
                - np.mean([_side_mean(get, "A", n, x) for x in (0.01, 0.05)])
            ),
        )
        for n in (3, 7)
    ),
)


def findings_table(runs: dict[str, dict[int, list[dict]]]) -> str:
    """The paper's findings, each as the paper's own figure and ours per seed."""
    names = list(runs)
    any_run = next(iter(runs[names[0]].values()))

    def paper_get(env: str, sensors: int, noise: float) -> dict:
        c = cell(any_run, env, sensors, noise)
        return {"left": c["paper_left"], "right": c["paper_right"]}

    head = "| finding | paper | " + " | ".join(f"{n} (per seed)" for n in names) + " |"
    lines = [head, "|---|---|" + "---|" * len(names)]
    for label, f in FINDINGS:
        vals = []
        for n in names:
            per_seed = [
                f(lambda e, k, x, cells=runs[n][s]: cell(cells, e, k, x)) for s in sorted(runs[n])
            ]
            vals.append(" / ".join(f"{v:+.2f}" for v in per_seed))
        lines.append(f"| {label} | {f(paper_get):+.2f} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def expert_table(runs: dict[str, dict[int, list[dict]]]) -> str:
    lines = [
        "| experiment | env | sensors | expert steps (paper: A 26.3 ± 1.6, B 34.9 ± 1.5) |",
        "|---|---|---|---|",
    ]
    for n, by_seed in runs.items():
        for env in ("A", "B"):
            for sensors in (3, 7):
                d = [cell(c, env, sensors, 0.01)["demos"] for c in by_seed.values()]
                m = np.mean([x["steps_mean"] for x in d])
                sd = np.mean([x["steps_sd"] for x in d])
                lines.append(f"| {n} | {env} | {sensors} | {m:.2f} ± {sd:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="folder of <experiment>_s<seed>/ run folders")
    args = parser.parse_args(argv)
    runs = load(args.root)
    if not runs:
        raise SystemExit(f"no <experiment>_s<seed>/tables.json under {args.root}")
    print(success_table(runs), end="\n\n")
    print(cue_split_table(runs), end="\n\n")
    print(findings_table(runs), end="\n\n")
    print(expert_table(runs), end="\n\n")
    print(difficulty_table(runs))


if __name__ == "__main__":
    main()
