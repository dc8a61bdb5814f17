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


#: Placeholder in a case's overrides for its user config folder's ``file://`` URL.
USER_CONF = "@USER_CONF@"


def _model_text() -> str:
    """The packaged ``esn`` model file, the base every model-file case edits."""
    from tmaze.app import CONF_DIR

    return (CONF_DIR / "model" / "esn.yaml").read_text()


#: A user's model file (``model=mine`` from ``hydra.searchpath``): how each case edits it.
MODEL_FILE_EDITS: tuple[tuple[str, Any], ...] = (
    ("a copy", lambda t: t),
    ("30 units", lambda t: t.replace("units: 500", "units: 30")),
    ("a tab", lambda t: t.replace("  ", "\t", 1)),
    ("a duplicate key", lambda t: t + "name: other\n"),
    ("a python tag", lambda t: t + "x: !!python/object/apply:os.system ['echo fuzz']\n"),
    ("an unclosed bracket", lambda t: t + "x: [1, 2\n"),
    ("not UTF-8", lambda t: t + "# \udcff\n"),
    ("a list", lambda t: "- 1\n- 2\n"),
    ("empty", lambda t: ""),
    ("os.system as a node", lambda t: t.replace("reservoirpy.nodes.Reservoir", "os.system")),
    ("builtins.eval as a node", lambda t: t.replace("reservoirpy.nodes.Ridge", "builtins.eval")),
    ("a user module not allowed", lambda t: t.replace("reservoirpy.nodes.Ridge", "mymod.Node")),
    ("a missing env variable", lambda t: t.replace("name: esn", "name: ${oc.env:TMAZE_NOPE}")),
    ("an unknown defaults entry", lambda t: "defaults:\n  - nope\n" + t),
    ("an edge to a missing node", lambda t: t + "  - [reservoir, nowhere]\n"),
    ("a billion units", lambda t: t.replace("units: 500", "units: 1000000000")),
    ("a negative spectral radius", lambda t: t.replace("sr: ", "sr: -", 1)),
    ("nested 5000 deep", lambda t: "x: " + "[" * 5000 + "]" * 5000 + "\n"),
)

#: ``hydra.*`` settings and launcher / logging groups.
HYDRA_OVERRIDES = (
    "hydra.job.chdir=true",
    "hydra.run.dir=/proc/nope",
    "hydra.run.dir=/dev/null/x",
    "hydra.run.dir=''",
    "hydra.sweep.dir=/proc/nope",
    "hydra.output_subdir=null",
    "hydra.output_subdir=../../x",
    "hydra.output_subdir=/tmp/tmaze_fuzz_subdir",
    "hydra.job.name=../x",
    "hydra/launcher=nope",
    "hydra/sweeper=optuna",
    "hydra/job_logging=disabled",
    "hydra/hydra_logging=none",
    "hydra.verbose=true",
    "hydra.mode=MULTIRUN",
    "hydra.job.env_set.OMP_NUM_THREADS=64",
    "hydra.searchpath=[file:///nonexistent]",
    "hydra.searchpath=[pkg://nope]",
    "hydra.searchpath=[nowhere]",
    "+hydra.foo=1",
    "~hydra.run",
    "hydra.runtime.cwd=/",
    "hydra.job.config_name=train",
)

#: Additions, deletions and forced additions.
PREFIX_OVERRIDES = (
    "~env.horizon",
    "~model",
    "~model.nodes.reservoir",
    "~model.edges",
    "~seed",
    "~protocol",
    "~env",
    "~tracking",
    "~limits",
    "~stage",
    "~model.nodes.reservoir.units",
    "~debug",
    "++env.horizon=50",
    "++env.horizn=1",
    "++model.nodes.reservoir.units=30",
    "+env=B",
    "+seed=1",
    "+debug=quick",
    "+model.nodes.extra={_target_:reservoirpy.nodes.Ridge}",
    "+limits.max_units=1",
)

#: Interpolations: unresolvable, cyclic, resolvers, and ones that resolve to valid values.
INTERPOLATION_OVERRIDES = (
    "env.horizon=${nope}",
    "env.horizon=${env.horizon}",
    "env.horizon=${oc.env:HOME}",
    "env.horizon=${oc.env:TMAZE_NOPE}",
    "env.horizon=${oc.env:TMAZE_NOPE,40}",
    "env.horizon=${oc.decode:'[1,2]'}",
    "env.horizon=${oc.create:{a:1}}",
    "model.nodes.reservoir.units=${env.horizon}",
    "study=${oc.env:HOME}",
    "study=${now:%Y}",
    "study=${hydra:runtime.cwd}",
    "seed=${oc.select:nope,3}",
    "env.horizon='${oc.env:HOME,1}'",
    "env.horizon=${${nope}}",
    "model.name=${model.nodes.reservoir.units}",
    "robot.n_sensors=${oc.decode:'7'}",
)

#: Keys whose values become folder, run, experiment and model names.
NAME_KEYS = ("study", "model.name", "tracking.experiment")
NAME_VALUES = (
    "x" * 100,
    "x" * 101,
    "x" * 255,
    "x" * 256,
    "x" * 5000,
    "é" * 40,
    "a/b",
    "'a b'",
    "-x",
    ".hidden",
    "CON",
    "'a\nb'",
)

#: Tracking URIs, with the store opened (``tracking=default`` from a temporary folder).
URI_VALUES = (
    "garbage://x",
    "file:///tmp/tmaze_fuzz_store",
    "mlruns",
    "''",
    "sqlite://relative.db",
    "'sqlite:///:memory:'",
    "sqlite:///fuzz_store.db",
    "sqlite:////proc/nope/x.db",
    "http://127.0.0.1:9",
    "https://example.invalid",
    "postgresql://u@h/db",
    "mysql://u@h/db",
    "mssql://u@h/db",
    "databricks",
    "s3://bucket/x",
    "models:/x",
    "'sqlite:///x.db?mode=ro'",
)

#: Pairs that pass one at a time and fail together.
COMBINED_OVERRIDES = (
    ("env.sign_y_min=80", "env.sign_y_max=60"),
    ("env.corridor_left_x=250", "env.corridor_right_x=150"),
    ("robot.radius=20", "env.arm_width=30"),
    ("env.horizon=5", "env.warmup_steps=100"),
    ("env.start_y=500", "env.corridor_length=100"),
    ("env.wall_hue=0.5", "env.sign_hue=0.5"),
    ("evaluator.sensor_noise=0.5", "robot.n_sensors=3"),
    ("model.nodes.reservoir.units=5000", "protocol.reservoirs=1000"),
    ("env.horizon=2000", "protocol.reservoirs=50"),
    ("demonstrator.n_demos=1", "protocol.reservoirs=1"),
    ("seed=1", "seed=2"),
    ("env=B", "env.corridor_scale=0.5"),
    ("model=deep_esn", "model.nodes.reservoir.units=30"),
    ("model=no_memory", "model.edges=[[input,reservoir],[reservoir,readout]]"),
)
#: Leaves the random pairs draw from, each scaled by 10**U(-0.5, 0.5) from its default.
COMBINED_LEAF_PREFIXES = ("env.", "robot.", "evaluator.", "demonstrator.", "model.nodes.")


def extended_cases(seed: int = 0, n_combined: int = 40) -> list[Case]:
    """The kinds the leaf fuzz never tried (issue 19, item 7): user model files, ``hydra.*``
    settings, ``+``/``++``/``~`` overrides, interpolations, long and odd names, tracking
    URIs, and keys combined -- named pairs and ``n_combined`` random pairs of in-range values."""
    from tmaze.app import compose_config
    from tmaze.rng import generator

    text = _model_text()
    cases = [
        Case(
            "paper",
            f"hydra.searchpath=[{USER_CONF}]",
            family="model_file",
            extra=("model=mine",),
            files=(("model/mine.yaml", edit(text)),),
            named=name == "a copy",
        )
        for name, edit in MODEL_FILE_EDITS
    ]
    cases += [Case("paper", o, family="hydra") for o in HYDRA_OVERRIDES]
    cases += [Case("paper", o, family="prefix") for o in PREFIX_OVERRIDES]
    cases += [Case("paper", o, family="interpolation") for o in INTERPOLATION_OVERRIDES]
    cases += [Case("paper", f"{k}={v}", family="name") for k in NAME_KEYS for v in NAME_VALUES]
    cases += [Case("paper", f"tracking.uri={v}", family="uri") for v in URI_VALUES]
    cases += [Case("paper", a, family="combined", extra=(b,)) for a, b in COMBINED_OVERRIDES]
    leaves = [
        (k, v)
        for k, v in schema_leaves(compose_config("paper"))
        if k.startswith(COMBINED_LEAF_PREFIXES)
        and isinstance(v, (int, float))
        and not isinstance(v, bool)
        and v != 0
    ]
    rng = generator(seed, "fuzz", "combined")
    for _ in range(n_combined):
        picked = rng.choice(len(leaves), size=2, replace=False)
        overrides = []
        for i in picked:
            key, default = leaves[int(i)]
            value = default * 10 ** rng.uniform(-0.5, 0.5)
            text_value = str(max(1, round(value))) if isinstance(default, int) else _number(value)
            overrides.append(f"{key}={text_value}")
        cases.append(Case("paper", overrides[0], family="combined", extra=(overrides[1],)))
    return cases


#: Families whose effect only a stage process shows (folders, stores, Hydra's own run).
SUBPROCESS_FAMILIES = ("hydra", "uri")


@dataclass(frozen=True)
class Case:
    """Hydra overrides on one stage's primary config: ``override`` (its key names the case)
    and ``extra`` ones with it; ``files`` are ``(path, text)`` config files written under a
    user config folder first, whose ``file://`` URL replaces :data:`USER_CONF` in the
    overrides (a user's own model file on ``hydra.searchpath``)."""

    stage: str
    override: str
    named: bool = False
    family: str = "leaf"
    extra: tuple[str, ...] = ()
    files: tuple[tuple[str, str], ...] = ()

    @property
    def key(self) -> str:
        return self.override.partition("=")[0].lstrip("+~")

    def overrides(self, user_conf: Path | None = None) -> list[str]:
        """The overrides, :data:`USER_CONF` replaced by ``user_conf``'s ``file://`` URL."""
        url = f"file://{user_conf}" if user_conf is not None else USER_CONF
        return [o.replace(USER_CONF, url) for o in (self.override, *self.extra)]

    def write_files(self, user_conf: Path) -> None:
        for name, text in self.files:
            path = user_conf / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(text.encode("utf-8", "surrogateescape"))

    @property
    def label(self) -> str:
        return " ".join((self.override, *self.extra))


@dataclass
class Outcome:
    """How a :class:`Case` ended: one of :data:`KINDS`, the message or reason, the time;
    ``override`` is the case's :attr:`Case.label` (all its overrides)."""

    stage: str
    override: str
    named: bool
    kind: str
    detail: str
    seconds: float
    family: str = "leaf"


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
    """The named cases, then every leaf of the ``paper`` config (``inputs.*`` of ``train``);
    :func:`extended_cases` gives the kinds beyond one leaf."""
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
    with (
        initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"),
        tempfile.TemporaryDirectory(prefix="tmaze-fuzz-conf-") as tmp,
    ):
        for num, case in enumerate(cases):
            start = time.perf_counter()
            kind, detail = "traceback", ""
            user_conf = Path(tmp) / f"case{num}"
            case.write_files(user_conf)
            user_conf.mkdir(exist_ok=True)
            # a case's relative paths (cache.dir=abc, ../../x) land in the case's own folder,
            # not in the checkout the tests run from
            workdir = Path(tmp) / f"work{num}" / "a" / "b"
            workdir.mkdir(parents=True)
            try:
                with _time_limit(timeout_s), contextlib.chdir(workdir):
                    kind, detail = _classify(
                        case, case.overrides(user_conf), compose, check_stage, check_paper_cells
                    )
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
                    case.label,
                    case.named,
                    kind,
                    detail,
                    time.perf_counter() - start,
                    case.family,
                )
            )
    return outcomes


def _classify(
    case: Case, overrides: list[str], compose: Any, check_stage: Any, check_paper_cells: Any
) -> tuple:
    from tmaze.app import check_group_overrides, check_hydra

    check_group_overrides(overrides)  # what a stage's main() checks before Hydra
    cfg = compose(case.stage, overrides=overrides, return_hydra_config=True)
    check_hydra(cfg.hydra, chdir_back=False)
    choices = dict(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]
    keys = [o.partition("=")[0].lstrip("+~") for o in overrides]
    precheck = check_paper_cells if any(k.startswith("protocol.") for k in keys) else None
    check_stage(cfg, case.stage, choices, overrides, precheck)
    shrink = {k: v for k, v in SHRINK.items() if k not in keys}
    small = compose(case.stage, overrides=_apply_shrink(overrides, shrink, case.key))
    problem = oracle(small)
    return ("sensible", "") if problem is None else ("nonsense", problem)


def _subprocess_stage(case: Case) -> tuple[str, list[str]]:
    keys = [o.partition("=")[0].lstrip("+~") for o in (case.override, *case.extra)]
    if case.key.startswith("inputs."):
        return "train", []
    if any(k.startswith("protocol.") for k in keys) or case.key == "env.name":
        return "paper", [f"{k}={v}" for k, v in PAPER_SHRINK.items() if k not in keys]
    return "evaluate", []


def _check_outputs(run_dir: Path, stage: str, overrides: Sequence[str]) -> str | None:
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
    # the geometry's keys: Hydra's own settings and the user's model file play no part
    kept = [o for o in overrides if not o.lstrip("+~").startswith(("hydra", "model"))]
    cfg = compose_config(stage, kept)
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


#: How a stage's one-line refusals begin (``tmaze.app.stage_main``), exit status 2.
ERROR_PREFIXES = ("config error:", "tracking error:", "input error:")


def run_subprocess(case: Case, run_dir: Path, timeout_s: float = 300.0) -> Outcome:
    """Run ``case`` as a real stage process with tracking off, its output folder ``run_dir``
    (which must not exist yet), from ``run_dir``'s parent; classify it."""
    stage, extra = _subprocess_stage(case)
    workdir = run_dir.parent
    workdir.mkdir(parents=True, exist_ok=True)
    user_conf = workdir / f"{run_dir.name}-conf"
    case.write_files(user_conf)
    overrides = case.overrides(user_conf)
    keys = [o.partition("=")[0].lstrip("+~") for o in overrides]
    shrink = [f"{k}={v}" for k, v in SUBPROCESS_SHRINK.items() if k not in keys]
    # a tracking URI is only opened with tracking on: the default store, in workdir
    tracking = "tracking=default" if case.family == "uri" else "tracking=off"
    args = [*overrides, tracking, "debug=quick", *shrink, *extra]
    if not any(k.startswith(("hydra.run", "hydra.mode")) for k in keys):
        args.append(f"hydra.run.dir={run_dir}")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    env.pop("HYDRA_FULL_ERROR", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    before = {p.name for p in workdir.iterdir()}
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
        # one documented line: a config error names the key and what is allowed; a store
        # that cannot be opened, or an input product refused, says what and where
        lines = [ln for ln in stderr.splitlines() if ln.startswith(ERROR_PREFIXES)]
        if "Traceback" in stderr or proc.returncode not in (0, 2):
            kind, detail = "traceback", stderr.strip()[-500:]
        elif proc.returncode == 2:
            made = sorted(p.name for p in workdir.iterdir() if p.name not in before)
            documented = lines and (_one_line(lines[0]) or not lines[0].startswith("config"))
            ok = len(lines) == 1 and documented and not made
            kind = "rejected" if ok else "traceback"
            detail = lines[0] if lines else stderr.strip()[-500:]
        else:
            # the oracle composes what the stage composed (its later overrides win, as there)
            given = [a for a in args if not a.startswith("hydra.")]
            problem = _check_outputs(run_dir, stage, given) if run_dir.exists() else None
            kind, detail = ("sensible", "") if problem is None else ("nonsense", problem)
    seconds = time.perf_counter() - start
    return Outcome(stage, case.label, case.named, kind, detail, seconds, case.family)


def counts(outcomes: Sequence[Outcome]) -> dict[str, int]:
    """Outcomes per kind, every kind present."""
    found = Counter(o.kind for o in outcomes)
    return {k: found.get(k, 0) for k in KINDS}


def _report(title: str, outcomes: Sequence[Outcome]) -> dict[str, Any]:
    """Print the counts and every case that is neither rejected nor sensible; the record
    keeps every accepted case in full and, of the rejected ones, the override and message."""
    c = counts(outcomes)
    print(f"{title}: {len(outcomes)} cases: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    families = sorted({o.family for o in outcomes})
    by_family = {f: counts([o for o in outcomes if o.family == f]) for f in families}
    for family, found in by_family.items():
        shown = ", ".join(f"{k} {v}" for k, v in found.items() if v)
        print(f"  {family:13s} {sum(found.values()):4d}: {shown}")
    for o in outcomes:
        if o.kind not in ("rejected", "sensible"):
            print(f"  {o.kind:9s} {o.stage} {o.override}: {o.detail[:200]}")
    return {
        "cases": len(outcomes),
        "counts": c,
        "by_family": by_family,
        "accepted": [asdict(o) for o in outcomes if o.kind != "rejected"],
        "rejected": {o.override: o.detail[:120] for o in outcomes if o.kind == "rejected"},
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the random values")
    parser.add_argument("--quick", action="store_true", help="only the issue's named cases")
    parser.add_argument("--timeout", type=float, default=60.0, help="[s] per in-process case")
    parser.add_argument("--subprocess", type=int, default=0, help="cases run as stage processes")
    parser.add_argument(
        "--extended-subprocess",
        action="store_true",
        help="also run every case of the extended families (extended_cases) as a stage process",
    )
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "fuzz_results.json")
    args = parser.parse_args(argv)

    cases = fuzz_cases(args.seed, quick=args.quick)
    extended = extended_cases(args.seed, n_combined=4 if args.quick else 40)
    if args.quick:  # the first two of each family
        seen: Counter[str] = Counter()
        extended = [c for c in extended if (seen.update([c.family]) or seen[c.family]) <= 2]
    in_process = [*cases, *(c for c in extended if c.family not in SUBPROCESS_FAMILIES)]
    command = "python -m benchmarks.fuzz_config " + " ".join(argv or sys.argv[1:])
    results: dict[str, Any] = {"command": command.strip(), "seed": args.seed}
    results["in_process"] = _report("in process", run_in_process(in_process, args.timeout))
    if args.subprocess:
        picked = [c for c in cases if c.named]
        rest = [c for c in cases if not c.named]
        rng = np.random.default_rng(args.seed)
        picked += [rest[i] for i in rng.permutation(len(rest))]
        with tempfile.TemporaryDirectory(prefix="tmaze-fuzz-") as tmp:
            chosen = picked[: args.subprocess]
            runs = [run_subprocess(c, Path(tmp) / f"run{i}") for i, c in enumerate(chosen)]
        results["subprocess"] = _report("as stage processes", runs)
    if args.extended_subprocess:
        with tempfile.TemporaryDirectory(prefix="tmaze-fuzz-") as tmp:
            runs = [
                run_subprocess(c, Path(tmp) / f"case{i}" / "run") for i, c in enumerate(extended)
            ]
        results["extended_subprocess"] = _report("extended, as stage processes", runs)
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    print(f"written {args.output}")
    return results


if __name__ == "__main__":
    main()
