"""Fuzz every leaf of the stage configs with bad values (issue 12).

    python -m benchmarks.fuzz_config                    # in process: every leaf, ~10 values
    python -m benchmarks.fuzz_config --subprocess 60    # plus 60 cases as real stage runs
    python -m benchmarks.fuzz_config --quick            # the issue's named examples only

Each case is one Hydra override ``key=value`` on the composed ``paper`` config (``inputs.*``
on ``train``): for every leaf of the schema, non-finite, huge, negative, zero, wrong-type,
empty and path-like values plus random ones (from ``tmaze.rng``, so the cases are the same on
every run), and the examples the issue names. Every case ends as one of

* ``rejected``: one line naming a key, before any work (a ``ConfigError``, or a Hydra
  composition error that the stages turn into one line);
* ``sensible``: accepted, and the oracle holds: the maze fits (:func:`geometry_problem`:
  walls of positive length, start pose and jitter inside the free space, corridor and arms
  wider than the robot, goals inside the arms) and, on the config shrunk to a tiny protocol
  (1 reservoir of 20 units, 4 demonstrations, 2 test runs), every pose of the
  demonstrations and of the closed-loop test is finite and inside the free space (the
  robot's disc within the walls), the scripted expert reaches a goal at least once (else
  its steps are NaN), controller outputs and the cell's success rates are finite;
* ``nonsense``: accepted, but the oracle fails (the reason is recorded);
* ``traceback``: any other exception;
* ``hang``: longer than ``--timeout`` seconds.

In process, validation is :func:`tmaze.app.check_group_overrides` and
:func:`tmaze.app.check_stage` on the full (unshrunk) config, as a stage runs them (the paper stage's per-cell precheck only for ``protocol.*`` keys, where cells
differ from the parent config). ``--subprocess N`` also runs N cases (the named ones first) as
``python -m pipelines.<stage> <override> tracking=off debug=quick`` and classifies them by exit
status, stderr, the output folder and the written episodes. Counts are printed and written
to ``benchmarks/fuzz_results.json`` with every non-sensible case.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

REPO = Path(__file__).resolve().parents[1]
KINDS = ("rejected", "sensible", "traceback", "hang", "nonsense")

#: The bad inputs issue 12 names (QA's 172 included these), as overrides.
NAMED_OVERRIDES = (
    "env.sign_y_min=0",
    "env.corridor_scale=inf",
    "env.start_heading_deg=nan",
    "robot.turn_noise_deg=inf",
    "evaluator.sensor_noise=inf",
    "env.arm_width=5",
    "robot.radius=60",
    "env.goal_depth=1000",
    "model.nodes.readout.ridge=-1",
    "model.nodes.reservoir.units=0",
    "model.nodes.reservoir.units=-5",
    "model.nodes.reservoir.units=1e7",
    "model.nodes.reservoir.units=abc",
    "model.nodes.reservoir.sr=nan",
    "model.nodes.reservoir._target_=nope.Reservoir",
    "model.nodes.reservoir._target_=builtins.open",
    "model.edges=[]",
    "seed=-1",
    "study=",
    "protocol.envs=[]",
    "robot.n_sensors=10000",
    "env.horizon=1000000",
    "protocol.reservoirs=100000",
    "model.nodes.reservoir.units=10000000",
    "study=../../../x",
    "stage=../../x",
    "env.name=X",
    "+env.horizn=100",
    "+foo=1",
    "+model.nodes.reservoir.foo=1",
    "+model.nodes.reservoir.activation={_target_:builtins.open,file:/tmp/tmaze_fuzz.pth,mode:w}",
)
#: Named cases of the chained stages (``inputs.*`` exist on train and evaluate).
NAMED_TRAIN_OVERRIDES = ("inputs.demos=demos.npz", "inputs.demos=/nonexistent/demos.npz")

#: Shrinks the protocol for the oracle's tiny run (a case's own key wins over these).
SHRINK = {
    "protocol.reservoirs": "1",
    "protocol.runs_per_reservoir": "2",
    "demonstrator.n_demos": "4",
    "model.nodes.reservoir.units": "20",
}
#: ... and for subprocess runs, on top of ``debug=quick``.
SUBPROCESS_SHRINK = {"model.nodes.reservoir.units": "20"}
PAPER_SHRINK = {"protocol.sensors": "[3]", "protocol.noises": "[0.01]"}

_TARGETS = (
    "nope.Foo",
    "builtins.open",
    "os.system",
    "reservoirpy.nodes.ridge.np.load",
    "reservoirpy.nodes.Input",
    "reservoirpy.nodes.Reservoir",
    "reservoirpy.nodes.Ridge",
    "reservoirpy.nodes.LMS",
    "''",
    "abc",
)
_EDGES = (
    "[[input,readout]]",
    "[[input,reservoir]]",
    "[[input,reservoir],[reservoir,readout],[readout,reservoir]]",
    "[[input,reservoir],[reservoir,readout],[readout,reservoir,1]]",
    "[[reservoir,readout]]",
    "[[input,reservoir,-1],[reservoir,readout]]",
    "[[input,reservoir],[reservoir,readout,1.5]]",
    "[[input,reservoir],[reservoir,readout],[input,readout]]",
)
_INPUT_SPECS = (
    "demos.npz",
    "/nonexistent/x.npz",
    "''",
    "../../etc/passwd",
    "/tmp",
    "0123456789abcdef0123456789abcdef",
    "runs:/0123456789abcdef0123456789abcdef/demos",
    "runs:/0123456789abcdef0123456789abcdef/demos.npz",
    "runs:/xyz/demos.npz",
    "models:/controller/1",
    "http://example.invalid/x.npz",
)


@dataclass(frozen=True)
class Case:
    """One Hydra override on one stage's primary config."""

    stage: str
    override: str
    named: bool = False

    @property
    def key(self) -> str:
        return self.override.partition("=")[0].lstrip("+~")


@dataclass
class Outcome:
    """How a :class:`Case` ended: one of :data:`KINDS`, the message or reason, the time."""

    stage: str
    override: str
    named: bool
    kind: str
    detail: str
    seconds: float


def schema_leaves(cfg: DictConfig) -> list[tuple[str, Any]]:
    """``(dotted key, value)`` of every leaf (lists count as leaves) of a composed config."""
    out: list[tuple[str, Any]] = []

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, DictConfig):
            for k in node.keys():
                walk(node._get_node(k), f"{prefix}.{k}" if prefix else str(k))
        elif isinstance(node, ListConfig):
            out.append((prefix, OmegaConf.to_container(node, resolve=True)))
        else:
            out.append((prefix, node._value() if hasattr(node, "_value") else node))

    walk(cfg, "")
    return out


def _number(x: float) -> str:
    return repr(float(x)) if isinstance(x, float) else str(x)


def fuzz_values(key: str, default: Any, rng: np.random.Generator) -> list[str]:
    """Override values for one leaf: generic bad values of its type, then 2 random ones."""
    leaf = key.rpartition(".")[2]
    if leaf == "_target_":
        return list(_TARGETS)
    if key == "model.edges":
        return ["[]", "3", "abc", *_EDGES]
    if key.startswith("inputs."):
        return list(_INPUT_SPECS)
    if isinstance(default, bool):
        return ["abc", "2", "''", "nan", "[]"]
    if isinstance(default, int):
        d = abs(default)
        return [
            "0",
            "-1",
            "-5",
            "10000000",
            "1e7",
            "2.5",
            "nan",
            "abc",
            "''",
            str(int(rng.integers(0, 4 * d + 5))),
            str(int(rng.integers(-d - 3, 0))),
        ]
    if isinstance(default, float):
        scale = abs(default) or 1.0
        return [
            "nan",
            "inf",
            "-inf",
            "0",
            "-1",
            "1e300",
            "1e12",
            "abc",
            "''",
            "true",
            _number(scale * 10 ** rng.uniform(-2, 2)),
            _number(-scale * 10 ** rng.uniform(-2, 2)),
        ]
    if isinstance(default, str) or default is None:
        return ["''", "../../x", ".", "..", "/tmp/x", "'a b'", "abc", "1", "nan", "x" * 300]
    if isinstance(default, list):
        values = ["[]", "[nan]", "[-1]", "[abc]", "[1e300]", "['..']", "3", "[0]"]
        if default:
            values.append(f"[{default[0]},{default[0]}]")
            pick = rng.permutation(len(default))[: max(1, len(default) - 1)]
            values.append("[" + ",".join(str(default[i]) for i in sorted(pick)) + "]")
        return values
    return ["''", "nan", "abc"]


def fuzz_cases(seed: int = 0, quick: bool = False) -> list[Case]:
    """The named cases, then every leaf of the ``paper`` config (``inputs.*`` of ``train``)."""
    from tmaze.app import compose_config
    from tmaze.rng import generator

    cases = [Case("paper", o, named=True) for o in NAMED_OVERRIDES]
    cases += [Case("train", o, named=True) for o in NAMED_TRAIN_OVERRIDES]
    if quick:
        return cases
    seen = {c.override for c in cases}
    for stage, keep in (("paper", lambda k: True), ("train", lambda k: k.startswith("inputs."))):
        for key, default in schema_leaves(compose_config(stage)):
            if not keep(key):
                continue
            for value in fuzz_values(key, default, generator(seed, "fuzz", key)):
                override = f"{key}={value}"
                if override not in seen:
                    seen.add(override)
                    cases.append(Case(stage, override))
    return cases


class _Hang(Exception):
    pass


@contextlib.contextmanager
def _time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`_Hang` in the main thread after ``seconds`` (SIGALRM)."""

    def on_alarm(signum: int, frame: Any) -> None:
        raise _Hang

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _free(geometry: Any, radius: float, xy: np.ndarray) -> np.ndarray:
    # the simulator keeps the disc of `radius` inside the walls; allow rounding
    return geometry.is_free(xy, max(radius - 1e-6, 0.0))


def geometry_problem(env: Any, robot: Any, geometry: Any) -> str | None:
    """The maze the issue calls fitting, as invariants: walls of positive length, the start
    pose and its jitter inside the free space, corridor and arms wider than the robot, each
    goal inside its arm. None if they hold."""
    lengths = np.sqrt(geometry.columns.ee.ravel())
    if not (np.all(np.isfinite(lengths)) and np.all(lengths > 0)):
        return f"wall segment of length {lengths.min():g}"
    diameter = 2 * robot.radius
    if env.corridor_right_x - env.corridor_left_x <= diameter or env.arm_width <= diameter:
        return f"corridor or arm not wider than the robot ({diameter:g} d.u.)"
    j = env.start_jitter_xy
    corners = np.array(
        [[env.start_x + a * j, env.start_y + b * j] for a in (-1, 1) for b in (-1, 1)]
    )
    if not np.all(_free(geometry, robot.radius, corners)):
        return "start pose +- jitter not inside the free space"
    left_goal = env.arm_left_end_x + env.goal_depth
    right_goal = env.arm_right_end_x - env.goal_depth
    if not (left_goal < env.corridor_left_x and right_goal > env.corridor_right_x):
        return f"goal_depth {env.goal_depth:g} reaches past the arm"
    return None


def oracle(cfg: DictConfig) -> str | None:
    """Run the tiny protocol of an accepted (shrunk) config; None if sensible, else why not."""
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.protocol import cell_summary, evaluate_controllers, train_controllers
    from tmaze.sim.geometry import MazeGeometry

    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    geometry = MazeGeometry.from_config(env)
    problem = geometry_problem(env, robot, geometry)
    if problem is not None:
        return problem
    trained = train_controllers(cfg, progress=False)
    for t in trained:
        d = t.demos
        for name in ("inputs", "poses", "final_poses"):
            if not np.all(np.isfinite(getattr(d, name))):
                return f"non-finite demonstration {name}"
        # demonstrations that end at the goal (demonstrator.end_at_goal) label no step after it
        steps = d.targets.shape[1]
        until_goal = np.arange(steps) < (
            env.warmup_steps + np.nan_to_num(d.steps_to_goal, nan=steps)[:, None]
        )
        if not np.all(np.isfinite(d.targets[until_goal])):
            return "non-finite demonstration targets before the goal"
        poses = np.concatenate([d.poses.reshape(-1, 3), d.final_poses])
        outside = ~_free(geometry, robot.radius, poses[:, :2])
        if outside.any():
            return f"demonstration pose outside the free space: {poses[outside][0, :2].tolist()}"
        if not np.isfinite(d.steps_to_goal).any():
            return "the scripted expert reaches no goal (NaN steps)"
    results = evaluate_controllers(cfg, [t.controller for t in trained], progress=False)
    traj = results.trajectory.reshape(-1, 3)
    if not np.all(np.isfinite(traj)):
        return "non-finite test trajectory"
    outside = ~_free(geometry, robot.radius, traj[:, :2])
    if outside.any():
        return f"test pose outside the free space: {traj[outside][0, :2].tolist()}"
    if not np.all(np.isfinite(results.outputs)):
        return "non-finite controller outputs"
    cell = cell_summary(env.name, robot.n_sensors, cfg.evaluator.sensor_noise, results)
    for k in ("left", "right", "overall"):
        if not (math.isfinite(cell[k]) and 0 <= cell[k] <= 1):
            return f"success rate {k}={cell[k]}"
    return None


def _one_line(text: str) -> bool:
    return bool(text) and "\n" not in text and "allowed:" in text


def _apply_shrink(overrides: Sequence[str], shrink: dict[str, str], key: str) -> list[str]:
    return [f"{k}={v}" for k, v in shrink.items() if k != key] + list(overrides)


def run_in_process(cases: Sequence[Case], timeout_s: float = 60.0) -> list[Outcome]:
    """Classify every case in this process (see the module docstring)."""
    from hydra import compose, initialize_config_dir

    from tmaze.app import CONF_DIR, as_config_error, check_paper_cells, check_stage
    from tmaze.config import ConfigError, register_configs

    register_configs()
    outcomes = []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for case in cases:
            start = time.perf_counter()
            kind, detail = "traceback", ""
            try:
                with _time_limit(timeout_s):
                    kind, detail = _classify(case, compose, check_stage, check_paper_cells)
            except _Hang:
                kind, detail = "hang", f"> {timeout_s:g} s"
            except ConfigError as err:
                kind, detail = ("rejected" if _one_line(str(err)) else "traceback"), str(err)
            except Exception as err:
                bad_input = as_config_error(err)
                if bad_input is not None and _one_line(str(bad_input)):
                    kind, detail = "rejected", str(bad_input)
                else:
                    kind, detail = "traceback", f"{type(err).__name__}: {err}"[:500]
            outcomes.append(
                Outcome(
                    case.stage,
                    case.override,
                    case.named,
                    kind,
                    detail,
                    time.perf_counter() - start,
                )
            )
    return outcomes


def _classify(case: Case, compose: Any, check_stage: Any, check_paper_cells: Any) -> tuple:
    from tmaze.app import check_group_overrides

    check_group_overrides([case.override])  # what a stage's main() checks before Hydra
    cfg = compose(case.stage, overrides=[case.override], return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]
    precheck = check_paper_cells if case.key.startswith("protocol.") else None
    check_stage(cfg, case.stage, choices, [case.override], precheck)
    small = compose(case.stage, overrides=_apply_shrink([case.override], SHRINK, case.key))
    problem = oracle(small)
    return ("sensible", "") if problem is None else ("nonsense", problem)


def _subprocess_stage(case: Case) -> tuple[str, list[str]]:
    if case.key.startswith("inputs."):
        return "train", []
    if case.key.startswith("protocol.") or case.key == "env.name":
        return "paper", [f"{k}={v}" for k, v in PAPER_SHRINK.items() if k != case.key]
    return "evaluate", []


def _check_outputs(run_dir: Path, stage: str, override: str) -> str | None:
    """The oracle on a finished stage's files: finite tables, episodes inside the maze."""
    from tmaze.app import compose_config
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.sim.geometry import MazeGeometry

    tables = run_dir / "tables.json"
    if tables.exists():
        for cell in json.loads(tables.read_text())["cells"]:
            for k in ("left", "right", "overall"):
                value = cell[k]
                if value is None or not (math.isfinite(value) and 0 <= value <= 1):
                    return f"tables.json {k}={value}"
    cfg = compose_config(stage, [override])
    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    geometry = MazeGeometry.from_config(env)
    problem = geometry_problem(env, robot, geometry)
    if problem is not None:
        return problem
    for path in sorted(run_dir.glob("episodes*.npz")):
        with np.load(path, allow_pickle=False) as data:
            traj = data["trajectory"].reshape(-1, 3)
        if not np.all(np.isfinite(traj)):
            return f"{path.name}: non-finite trajectory"
        if not np.all(_free(geometry, robot.radius, traj[:, :2])):
            return f"{path.name}: pose outside the free space"
    metrics = run_dir / "metrics.json"
    if metrics.exists():
        mean = json.loads(metrics.read_text())["mean"]
        if not all(math.isfinite(v) for v in mean.values()):
            return f"metrics.json {mean}"
    return None


def run_subprocess(case: Case, run_dir: Path, timeout_s: float = 300.0) -> Outcome:
    """Run ``case`` as a real stage process with tracking off, its output folder ``run_dir``
    (which must not exist yet), from ``run_dir``'s parent; classify it."""
    stage, extra = _subprocess_stage(case)
    workdir = run_dir.parent
    shrink = _apply_shrink([], SUBPROCESS_SHRINK, case.key)
    args = [case.override, "tracking=off", "debug=quick", *shrink, *extra]
    args.append(f"hydra.run.dir={run_dir}")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    env.pop("HYDRA_FULL_ERROR", None)
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", f"pipelines.{stage}", *args],
        cwd=workdir,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # this case's own process group
        proc.communicate()
        kind, detail = "hang", f"> {timeout_s:g} s"
    else:
        lines = [ln for ln in stderr.splitlines() if ln.startswith("config error:")]
        if "Traceback" in stderr or proc.returncode not in (0, 2):
            kind, detail = "traceback", stderr.strip()[-500:]
        elif proc.returncode == 2:
            ok = len(lines) == 1 and _one_line(lines[0]) and not run_dir.exists()
            kind = "rejected" if ok else "traceback"
            detail = lines[0] if lines else stderr.strip()[-500:]
        else:
            problem = _check_outputs(run_dir, stage, case.override)
            kind, detail = ("sensible", "") if problem is None else ("nonsense", problem)
    seconds = time.perf_counter() - start
    return Outcome(stage, case.override, case.named, kind, detail, seconds)


def counts(outcomes: Sequence[Outcome]) -> dict[str, int]:
    """Outcomes per kind, every kind present."""
    found = Counter(o.kind for o in outcomes)
    return {k: found.get(k, 0) for k in KINDS}


def _report(title: str, outcomes: Sequence[Outcome]) -> dict[str, Any]:
    """Print the counts and every case that is neither rejected nor sensible; the record
    keeps every accepted case in full and, of the rejected ones, the override and message."""
    c = counts(outcomes)
    print(f"{title}: {len(outcomes)} cases: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    for o in outcomes:
        if o.kind not in ("rejected", "sensible"):
            print(f"  {o.kind:9s} {o.stage} {o.override}: {o.detail[:200]}")
    return {
        "cases": len(outcomes),
        "counts": c,
        "accepted": [asdict(o) for o in outcomes if o.kind != "rejected"],
        "rejected": {o.override: o.detail[:120] for o in outcomes if o.kind == "rejected"},
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the random values")
    parser.add_argument("--quick", action="store_true", help="only the issue's named cases")
    parser.add_argument("--timeout", type=float, default=60.0, help="[s] per in-process case")
    parser.add_argument("--subprocess", type=int, default=0, help="cases run as stage processes")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "fuzz_results.json")
    args = parser.parse_args(argv)

    cases = fuzz_cases(args.seed, quick=args.quick)
    command = "python -m benchmarks.fuzz_config " + " ".join(argv or sys.argv[1:])
    results: dict[str, Any] = {"command": command.strip(), "seed": args.seed}
    results["in_process"] = _report("in process", run_in_process(cases, args.timeout))
    if args.subprocess:
        picked = [c for c in cases if c.named]
        rest = [c for c in cases if not c.named]
        rng = np.random.default_rng(args.seed)
        picked += [rest[i] for i in rng.permutation(len(rest))]
        with tempfile.TemporaryDirectory(prefix="tmaze-fuzz-") as tmp:
            chosen = picked[: args.subprocess]
            runs = [run_subprocess(c, Path(tmp) / f"run{i}") for i, c in enumerate(chosen)]
        results["subprocess"] = _report("as stage processes", runs)
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    print(f"written {args.output}")
    return results


if __name__ == "__main__":
    main()
