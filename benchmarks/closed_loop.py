"""Closed-loop throughput and the time to tables (issues 5 and 10).

    python -m benchmarks.closed_loop            # full run, ~5-8 minutes on 2 cores
    python -m benchmarks.closed_loop --quick    # smoke run, about a minute
    python -m benchmarks.closed_loop --baseline ../other-checkout   # compare with that tree

It

1. trains one paper cell's controllers once (10 reservoirs x 500 units, env A, 7 sensors, the
   composed default ``paper`` config) and runs its 300 test episodes through the reference
   path (per-episode reservoirpy ``Model.step``) and the batched engine (float64, then
   float32); prints robot-steps per second, their ratio, and whether outcomes and commands
   agree;
2. runs ``python -m pipelines.paper`` as a user does -- whole processes, tracking off and on
   (SQLite) -- for this tree and for commit 1510f7c (a temporary ``git worktree``, or
   ``--baseline``) side by side, interleaved, median of 3; checks that this tree gives the
   ``tables.json`` of :data:`TABLES_COMMIT` (the world's last intended change) byte for
   byte; and reports where this tree's seconds go
   (:mod:`benchmarks.phases`: imports, composition, training, closed loop, figures,
   logging);
3. measures batched throughput against batch size (robots) and reservoir size (units).

Everything goes to ``benchmarks/results.json`` (with the machine: CPU count, numpy, BLAS) and
``benchmarks/scaling.png``. BLAS runs on one thread, as the stages do: the work is spread
over robots (and the paper stage's pairs over worker processes), not over BLAS threads.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported anywhere

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from omegaconf import DictConfig  # noqa: E402
from threadpoolctl import threadpool_info, threadpool_limits  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent

#: The paper cell benchmarked side by side (the stages' defaults: env A, 7 sensors, esn 500).
CELL = ["env=A", "robot=sensors7", "tracking=off"]
QUICK_CELL = [
    *CELL,
    "protocol.reservoirs=2",
    "protocol.runs_per_reservoir=6",
    "demonstrator.n_demos=8",
    "model.nodes.reservoir.units=100",
]
QUICK_PROTOCOL = [
    "tracking=off",
    "protocol.reservoirs=2",
    "protocol.runs_per_reservoir=4",
    "demonstrator.n_demos=6",
    "model.nodes.reservoir.units=60",
]


def cell_description(cfg: DictConfig) -> dict:
    """The cell a benchmark runs: env, sensor count, reservoir size and protocol size."""
    return {
        "env": cfg.env.name,
        "sensors": int(cfg.robot.n_sensors),
        "units": int(cfg.model.nodes.reservoir.units),
        "reservoirs": int(cfg.protocol.reservoirs),
        "runs_per_reservoir": int(cfg.protocol.runs_per_reservoir),
    }


def machine_info() -> dict:
    """What the figures were measured on."""
    import reservoirpy
    import scipy

    from tmaze.models.sparse import kernel_isa

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu_count": os.cpu_count(),
        "cpu": cpu,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "reservoirpy": reservoirpy.__version__,
        "sparse_kernel": kernel_isa(),
        "blas": [
            {k: v for k, v in lib.items() if k in ("internal_api", "version", "num_threads")}
            | {"architecture": lib.get("architecture")}
            for lib in threadpool_info()
        ],
        "load_average_at_start": load,
    }


def timed(fn: Callable[[], object], repeats: int) -> tuple[object, list[float]]:
    """Run ``fn`` ``repeats`` times; its last result and every wall time [s]."""
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return result, times


def robot_steps(results) -> int:
    """Controller steps of an :class:`~tmaze.evaluate.EpisodeResults` (episodes x T)."""
    return int(results.outputs.shape[0] * results.outputs.shape[1])


def compare(a, b) -> dict:
    """Outcome agreement and largest command / pose difference of two runs of the same
    episodes (non-finite commands compare equal when both are the same non-finite)."""
    both_nan = np.isnan(a.outputs) & np.isnan(b.outputs)
    same = (a.outputs == b.outputs) | both_nan
    diff = np.where(same, 0.0, np.abs(a.outputs - b.outputs))
    return {
        "outcomes_identical": bool(np.array_equal(a.outcome, b.outcome)),
        "outcomes_differing": int((a.outcome != b.outcome).sum()),
        "episodes": len(a.outcome),
        "max_abs_command_diff": float(np.nanmax(diff)) if diff.size else 0.0,
        "max_abs_pose_diff": float(np.abs(a.trajectory - b.trajectory).max()),
        "success_a": float(a.success.mean()),
        "success_b": float(b.success.mean()),
    }


def bench_cell(compose, repeats: int, quick: bool) -> dict:
    """Section 1: one cell through both paths, float64 and float32."""
    from tmaze.protocol import evaluate_controllers, train_controllers

    cfg = compose(QUICK_CELL if quick else CELL)
    t0 = time.perf_counter()
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    train_s = time.perf_counter() - t0

    def run(engine: str, dtype: str = "float64"):
        cfg.evaluator.engine, cfg.evaluator.dtype = engine, dtype
        return lambda: evaluate_controllers(cfg, controllers, progress=False)

    ref, ref_t = timed(run("reference"), 1)
    fast, fast_t = timed(run("batched"), repeats)
    f32, f32_t = timed(run("batched", "float32"), repeats)
    steps = robot_steps(fast)
    rate = lambda ts: steps / min(ts)  # noqa: E731  best of the repeats: least disturbed
    out = {
        "config": {
            **cell_description(cfg),
            "episodes": len(fast.outcome),
            "steps_per_episode": int(fast.outputs.shape[1]),
            "robot_steps": steps,
        },
        "train_s": train_s,
        "reference": {"seconds": ref_t, "robot_steps_per_s": rate(ref_t)},
        "batched_float64": {
            "seconds": fast_t,
            "robot_steps_per_s": rate(fast_t),
            "median_robot_steps_per_s": steps / statistics.median(fast_t),
        },
        "batched_float32": {"seconds": f32_t, "robot_steps_per_s": rate(f32_t)},
        "ratio_batched_over_reference": rate(fast_t) / rate(ref_t),
        "ratio_float32_over_reference": rate(f32_t) / rate(ref_t),
        "agreement_float64_vs_reference": compare(fast, ref),
        "agreement_float32_vs_reference": compare(f32, ref),
    }
    return out, controllers, cfg


BASELINE_COMMIT = "1510f7c"
"""The commit whole-process times are compared with (issue 10's starting point)."""


def _tracked(store: Path) -> list[str]:
    return [
        "force=true",
        f"tracking.uri=sqlite:///{store}/mlflow.db",
        f"tracking.artifact_root={store}/artifacts",
    ]


def _paper_run(tree: Path, overrides: list[str], run_dir: Path) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, its worker processes included) of
    ``python -m pipelines.paper`` in ``tree`` (its own code and conf)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(tree))
    cmd = [sys.executable, "-m", "pipelines.paper", *overrides, f"hydra.run.dir={run_dir}"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {tree} failed:\n{proc.stderr[-3000:]}")
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return wall, cpu


TABLES_COMMIT = "ba8bf45"
"""The last commit that changed the tables on purpose (issue 22: the demonstration counts
renamed, the CPU kind recorded -- a568e5c, then ba8bf45 left the kernel's build out of it;
before them 836f61c, the driving world of issue 17): this
tree must give its ``tables.json`` byte for byte. A change to the world that changes the
tables moves this constant; a speed-up never does."""


@contextlib.contextmanager
def _baseline_tree(path: Path | None, scratch: Path, commit: str = BASELINE_COMMIT):
    """``path``, or a temporary ``git worktree`` of ``commit`` (removed after)."""
    if path is not None:
        yield path.resolve()
        return
    tree = scratch / f"baseline-{commit}"
    git = ["git", "-C", str(REPO)]
    subprocess.run(
        [*git, "worktree", "add", "--detach", str(tree), commit],
        check=True,
        capture_output=True,
    )
    try:
        yield tree
    finally:
        subprocess.run([*git, "worktree", "remove", "--force", str(tree)], capture_output=True)


def bench_whole_process(baseline: Path | None, repeats: int, quick: bool) -> dict:
    """Section 2: ``python -m pipelines.paper`` as a user runs it, whole process, tracking
    off and on (a SQLite store warmed by one untimed run), this tree and the baseline
    side by side in one session (interleaved, median of ``repeats``); this tree's tables
    compared byte for byte with those of :data:`TABLES_COMMIT` (one untimed run) and of the
    baseline; and where this tree's seconds go
    (:mod:`benchmarks.phases`)."""
    extra = QUICK_PROTOCOL[1:] if quick else []
    with tempfile.TemporaryDirectory(prefix="tmaze-bench-") as tmp:
        scratch = Path(tmp)
        with _baseline_tree(baseline, scratch) as base:
            trees = {"this": REPO, "baseline": base}
            walls: dict[str, dict[str, list[float]]] = {k: {"off": [], "on": []} for k in trees}
            cpus: dict[str, dict[str, list[float]]] = {k: {"off": [], "on": []} for k in trees}
            for name, tree in trees.items():  # warm the stores (creation, migrations)
                store = scratch / name / "mlruns"
                _paper_run(tree, [*extra, *_tracked(store)], scratch / name / "warm")
            for r in range(repeats):
                for name, tree in trees.items():
                    for mode, overrides in (
                        ("off", ["tracking=off", *extra]),
                        ("on", [*extra, *_tracked(scratch / name / "mlruns")]),
                    ):
                        wall, cpu = _paper_run(tree, overrides, scratch / name / f"{mode}{r}")
                        walls[name][mode].append(wall)
                        cpus[name][mode].append(cpu)
            tables = {
                name: (scratch / name / "off0" / "tables.json").read_bytes() for name in trees
            }
            with _baseline_tree(None, scratch, TABLES_COMMIT) as reference:  # untimed
                _paper_run(reference, ["tracking=off", *extra], scratch / "reference")
                tables["reference"] = (scratch / "reference" / "tables.json").read_bytes()
            same_runs = all(
                (scratch / "this" / f"{mode}{r}" / "tables.json").read_bytes() == tables["this"]
                for mode in ("off", "on")
                for r in range(repeats)
            )
            phases, critical = {}, {}
            for mode, overrides in (
                ("off", ["tracking=off", *extra]),
                ("on", [*extra, *_tracked(scratch / "this" / "mlruns")]),
            ):
                for flag, into in (([], phases), (["--critical-path"], critical)):
                    run_dir = scratch / "this" / f"phases_{mode}{'_cp' if flag else ''}"
                    cmd = [sys.executable, "-m", "benchmarks.phases", *flag, *overrides]
                    proc = subprocess.run(
                        [*cmd, f"hydra.run.dir={run_dir}"],
                        cwd=REPO,
                        env=dict(os.environ, OMP_NUM_THREADS="1"),
                        capture_output=True,
                        text=True,
                        check=True,
                    )
                    into[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
    med = {k: {m: statistics.median(v) for m, v in w.items()} for k, w in walls.items()}
    med_cpu = {k: {m: statistics.median(v) for m, v in w.items()} for k, w in cpus.items()}
    return {
        "baseline": {
            "commit": BASELINE_COMMIT,
            "path": None if baseline is None else str(baseline),
        },
        "commands": {
            "off": "python -m pipelines.paper tracking=off" + " " + " ".join(extra),
            "on": "python -m pipelines.paper force=true tracking.uri=sqlite:///<tmp store>"
            + " "
            + " ".join(extra),
        },
        "repeats": repeats,
        "wall_s": walls,
        "median_wall_s": med,
        "cpu_s": cpus,
        "median_cpu_s": med_cpu,
        "load_average_after": list(os.getloadavg()),
        "speedup_off": med["baseline"]["off"] / med["this"]["off"],
        "speedup_on": med["baseline"]["on"] / med["this"]["on"],
        "tracking_cost_this": med["this"]["on"] / med["this"]["off"] - 1,
        "tracking_cost_baseline": med["baseline"]["on"] / med["baseline"]["off"] - 1,
        "tables_reference": TABLES_COMMIT,
        "tables_identical_to_reference": tables["this"] == tables["reference"],
        "tables_identical_to_baseline": tables["this"] == tables["baseline"],
        "tables_identical_across_runs": same_runs,
        "phases": phases,
        # on free cores a run takes about its critical path; the baseline is one process
        "critical_path_cpu_s": {
            "this": {m: critical[m]["critical_path_cpu_s"] for m in critical},
            "baseline": med_cpu["baseline"],
        },
        "critical_path": critical,
        "speedup_critical_path_off": med_cpu["baseline"]["off"]
        / critical["off"]["critical_path_cpu_s"],
        "speedup_critical_path_on": med_cpu["baseline"]["on"]
        / critical["on"]["critical_path_cpu_s"],
    }


def bench_batch_sizes(controllers: list, cfg, sizes: list[int], repeats: int) -> list[dict]:
    """Section 3: batched throughput against the number of robots stepped together (the
    cell's controllers, ``robots / controllers`` runs each)."""
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.evaluate import evaluate_closed_loop

    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    rows = []
    for b in sizes:
        n_c = min(len(controllers), b)
        runs = max(1, b // n_c)

        def run(n_c: int = n_c, runs: int = runs):
            return evaluate_closed_loop(
                controllers[:n_c], env, robot, 0.01, runs, cfg.seed, progress=False
            )

        res, ts = timed(run, repeats)
        steps = robot_steps(res)
        rows.append(
            {
                "robots": n_c * runs,
                "controllers": n_c,
                "seconds": ts,
                "robot_steps_per_s": steps / min(ts),
                "us_per_robot_step": 1e6 * min(ts) / steps,
            }
        )
        print(f"  batch {n_c * runs:5d} robots: {rows[-1]['robot_steps_per_s']:10.0f} steps/s")
    return rows


def bench_units(compose, units: list[int], repeats: int, quick: bool) -> list[dict]:
    """Section 4: batched throughput of a cell (controllers x runs) against reservoir size."""
    from tmaze.protocol import evaluate_controllers, train_controllers

    rows = []
    for n in units:
        cfg = compose([*(QUICK_CELL if quick else CELL), f"model.nodes.reservoir.units={n}"])
        controllers = [t.controller for t in train_controllers(cfg, progress=False)]
        row = {"units": n}
        for dtype in ("float64", "float32"):
            cfg.evaluator.dtype = dtype
            res, ts = timed(
                lambda cfg=cfg, controllers=controllers: evaluate_controllers(
                    cfg, controllers, progress=False
                ),
                repeats,
            )
            row[f"{dtype}_robot_steps_per_s"] = robot_steps(res) / min(ts)
            row[f"{dtype}_seconds"] = ts
        rows.append(row)
        print(
            f"  {n:5d} units: float64 {row['float64_robot_steps_per_s']:10.0f} steps/s, "
            f"float32 {row['float32_robot_steps_per_s']:10.0f} steps/s"
        )
    return rows


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    sizes = results["batch_size_scaling"]
    a.loglog(
        [r["robots"] for r in sizes],
        [r["robot_steps_per_s"] for r in sizes],
        "o-",
        label="batched float64",
    )
    ref = results["cell"]["reference"]["robot_steps_per_s"]
    a.axhline(ref, color="grey", ls="--", label="reference (per episode)")
    a.set(xlabel="robots stepped together", ylabel="robot-steps / s", title="batch size")
    a.legend()
    units = results["reservoir_size_scaling"]
    for dtype in ("float64", "float32"):
        b.loglog(
            [r["units"] for r in units],
            [r[f"{dtype}_robot_steps_per_s"] for r in units],
            "o-",
            label=f"batched {dtype}",
        )
    cell = results["cell"]["config"]
    b.set(
        xlabel="reservoir units",
        ylabel="robot-steps / s",
        title=f"reservoir size ({cell['reservoirs']} x {cell['runs_per_reservoir']} robots)",
    )
    b.legend()
    fig.suptitle(f"closed loop, env {cell['env']}, {cell['sensors']} sensors, 1 BLAS thread")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_whole_process(whole: dict) -> None:
    med = whole["median_wall_s"]
    base = whole["baseline"]["path"] or BASELINE_COMMIT  # --baseline: that checkout
    for mode, label in (("off", "tracking=off"), ("on", "tracking=sqlite")):
        print(
            f"  {label:16s} this {med['this'][mode]:6.2f} s   {base}"
            f" {med['baseline'][mode]:6.2f} s   speed-up"
            f" {whole['speedup_' + mode]:4.2f} x   (CPU s: this"
            f" {whole['median_cpu_s']['this'][mode]:.1f}, {base}"
            f" {whole['median_cpu_s']['baseline'][mode]:.1f})"
        )
    cp = whole["critical_path_cpu_s"]
    for mode in ("off", "on"):
        print(
            f"  critical path, tracking {mode}: this {cp['this'][mode]:.2f} CPU s"
            f" (serial + pool + tail), {base} {cp['baseline'][mode]:.2f}"
            f" (one process): {whole['speedup_critical_path_' + mode]:.2f} x"
        )
    print(
        f"  tracking costs {whole['tracking_cost_this']:.0%} of the untracked run"
        f" ({base}: {whole['tracking_cost_baseline']:.0%}); tables identical"
        f" to {TABLES_COMMIT}'s: {whole['tables_identical_to_reference']}"
        f" (to {base}'s: {whole['tables_identical_to_baseline']}; 1510f7c's world is not"
        " the calibrated one of issue 8)"
    )
    for mode in ("off", "on"):
        ph = whole["phases"][mode]
        print(f"  where the seconds go, tracking {mode} (one process, CPU s):")
        for name, sec in ph["phases_cpu_s"].items():
            if sec >= 0.005:
                print(f"    {name:52s} {sec:6.2f}")


def rerun_whole_process(args: argparse.Namespace) -> dict:
    """``--only-whole-process``: section 2 again, written over its part of ``--output``."""
    results = json.loads(args.output.read_text()) if args.output.exists() else {}
    print(f"whole process: python -m pipelines.paper, this tree vs {BASELINE_COMMIT}")
    whole = bench_whole_process(
        args.baseline, args.process_repeats or (1 if args.quick else 3), args.quick
    )
    whole["command"] = "python -m benchmarks.closed_loop --only-whole-process" + (
        " --quick" if args.quick else ""
    )
    whole["machine"] = machine_info()
    results["whole_process"] = whole
    report_whole_process(whole)
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.output}")
    return results


def bench_models(compose, models: list[str], repeats: int, quick: bool) -> dict:
    """``--compare-models``: the cell's batched float64 closed loop of each model (same cell,
    same batch, same seeds), each checked to run on the batched engine."""
    from tmaze.models.batched import compile_batched
    from tmaze.protocol import evaluate_controllers, train_controllers

    out: dict = {}
    for name in models:
        # (the quick cell's units=100 applies to every model's reservoir alike)
        cfg = compose([*(QUICK_CELL if quick else CELL), f"model={name}"])
        controllers = [t.controller for t in train_controllers(cfg, progress=False)]
        policy = compile_batched(controllers)
        if policy is None:
            raise SystemExit(f"model {name} does not run on the batched engine")
        cfg.evaluator.engine, cfg.evaluator.dtype = "batched", "float64"
        fast, times = timed(
            lambda cfg=cfg, cs=controllers: evaluate_controllers(cfg, cs, progress=False), repeats
        )
        steps = robot_steps(fast)
        out[name] = {
            "layout": policy.layout,
            "episodes": len(fast.outcome),
            "robot_steps": steps,
            "seconds": times,
            "robot_steps_per_s": steps / min(times),
        }
        print(
            f"  {name:16s} {out[name]['robot_steps_per_s']:10.0f} robot-steps/s"
            f" ({policy.layout} layout, {len(fast.outcome)} episodes, best of {repeats})"
        )
    first = out[models[0]]["robot_steps_per_s"]
    for name in models[1:]:
        out[name]["ratio_to_" + models[0]] = out[name]["robot_steps_per_s"] / first
        print(f"  {name} / {models[0]}: {out[name]['ratio_to_' + models[0]]:.2f}")
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny smoke run (seconds)")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs of each batched case")
    parser.add_argument("--output", type=Path, default=HERE / "results.json")
    parser.add_argument("--plot", type=Path, default=HERE / "scaling.png")
    parser.add_argument(
        "--skip-protocol", action="store_true", help="leave out the whole-process runs"
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help=f"a checkout to compare with (default: a temporary worktree of {BASELINE_COMMIT})",
    )
    parser.add_argument(
        "--process-repeats", type=int, default=None, help="runs of each whole-process case"
    )
    parser.add_argument(
        "--only-whole-process",
        action="store_true",
        help="run section 2 only and replace it in --output (the other sections are kept)",
    )
    parser.add_argument(
        "--compare-models",
        default=None,
        help="comma-separated model configs (e.g. esn,adaptive_esn): only the cell's batched "
        "closed loop of each, and their ratio to the first; prints, writes nothing",
    )
    args = parser.parse_args(argv)
    if args.compare_models:
        threadpool_limits(1)
        from hydra import compose, initialize_config_dir

        from tmaze.config import register_configs

        register_configs()
        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            print("cell: batched float64 closed loop per model, same seeds and batch")
            return bench_models(
                lambda o: compose(config_name="paper", overrides=o),
                args.compare_models.split(","),
                args.repeats or 3,
                args.quick,
            )
    if args.only_whole_process:
        return rerun_whole_process(args)
    repeats = args.repeats or (1 if args.quick else 3)
    sizes = [1, 10, 30] if args.quick else [1, 10, 30, 100, 300, 1000]
    units = [50, 100] if args.quick else [100, 200, 500, 1000, 2000]

    threadpool_limits(1)
    from hydra import compose, initialize_config_dir

    from tmaze.config import register_configs

    register_configs()
    results: dict = {
        "command": "python -m benchmarks.closed_loop" + (" --quick" if args.quick else "")
    }
    results["machine"] = machine_info()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cell_compose = lambda o: compose(config_name="paper", overrides=o)  # noqa: E731
        print("cell: reference vs batched, same seeds")
        cell, controllers, cell_cfg = bench_cell(cell_compose, repeats, args.quick)
        results["cell"] = cell
        c = cell["config"]
        print(
            f"  {c['reservoirs']} reservoirs x {c['runs_per_reservoir']} runs, {c['units']} units,"
            f" env {c['env']}, {c['sensors']} sensors: {c['robot_steps']} robot-steps"
        )
        for key, name in (
            ("reference", "reference (Model.step)"),
            ("batched_float64", "batched float64"),
            ("batched_float32", "batched float32"),
        ):
            print(f"  {name:24s} {cell[key]['robot_steps_per_s']:10.0f} robot-steps/s")
        print(f"  ratio batched/reference  {cell['ratio_batched_over_reference']:10.1f} x")
        for key, name in (("float64", "float64"), ("float32", "float32")):
            ag = cell[f"agreement_{key}_vs_reference"]
            print(
                f"  {name} vs reference: outcomes identical {ag['outcomes_identical']}"
                f" ({ag['outcomes_differing']} of {ag['episodes']} differ),"
                f" max |d command| {ag['max_abs_command_diff']:.3g}"
            )
        if not args.skip_protocol:
            print(f"whole process: python -m pipelines.paper, this tree vs {BASELINE_COMMIT}")
            whole = results["whole_process"] = bench_whole_process(
                args.baseline, args.process_repeats or (1 if args.quick else 3), args.quick
            )
            report_whole_process(whole)
        print("batch size scaling (batched float64)")
        results["batch_size_scaling"] = bench_batch_sizes(controllers, cell_cfg, sizes, repeats)
        print("reservoir size scaling")
        results["reservoir_size_scaling"] = bench_units(cell_compose, units, repeats, args.quick)
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    plot(results, args.plot)
    print(f"wrote {args.output} and {args.plot}")
    return results


if __name__ == "__main__":
    main()
