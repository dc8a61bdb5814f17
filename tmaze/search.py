"""Hyperparameter search with Optuna >= 4 as a Hydra sweeper (``hydra/sweeper=optuna``).

The sweeper plugin (``hydra_plugins/tmaze_optuna_sweeper``) is a thin shell around
:func:`run_search`. Each trial is one job of the multirun, sent to the configured launcher in
batches of ``n_jobs`` (so ``hydra/launcher=joblib`` runs them side by side); the job's stage
run nests under the sweep's parent run (:class:`~tmaze.tracking.MLflowSweepCallback`), and
its return value (the paper stage: ``success_mean``) is the trial's objective.

The study lives in a database (default ``optuna.db`` beside the SQLite MLflow store), opened
with ``load_if_exists``: running the same command again goes on where the last one stopped.
``n_trials`` is the number of finished trials the study should hold; trials a killed search
left RUNNING are marked FAIL (``tmaze.interrupted``) and asked again with the same values.

Every input is checked before any trial, in the launching process, by
:func:`search_problems` (called by the sweep callback before its parent run opens): one line
``<key>: <problem>; allowed: <what>`` per problem, exit status 2, nothing left behind. A
search whose trials would test on ``protocol.split=test`` is refused unless
``hydra.sweeper.allow_test=true`` (then tagged on the parent run).
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import logging
import math
import os
import socket
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tmaze.errors import NAME_ALLOWED, NAME_MAX_LENGTH, NAME_PATTERN, ConfigError, shown

log = logging.getLogger(__name__)

SAMPLERS = ("tpe", "random", "cmaes", "grid")
PRUNERS = ("none", "median", "successive_halving")
DIRECTIONS = ("maximize", "minimize")
SUMMARY_CSV = "search_summary.csv"
SUMMARY_MD = "search_summary.md"
HISTORY_PNG = "optimization_history.png"
IMPORTANCE_PNG = "param_importances.png"
TRIALS_FILE = "optuna_trials.json"
TAG_TRIAL = "tmaze.trial"
TAG_STATE = "tmaze.trial_state"
TAG_OBJECTIVE = "tmaze.objective"
TAG_STUDY = "tmaze.study_name"
TAG_STORAGE = "tmaze.optuna_storage"
TAG_ALLOW_TEST = "tmaze.search_allow_test"
TAG_BEST_TRIAL = "tmaze.best_trial"
TAG_BEST_VALUE = "tmaze.best_value"
ATTR_INTERRUPTED = "tmaze.interrupted"
ATTR_PID = "tmaze.pid"
ATTR_HOST = "tmaze.host"


def available_samplers() -> tuple[str, ...]:
    """Sampler names usable here: ``cmaes`` only when its package is installed."""
    has_cmaes = importlib.util.find_spec("cmaes") is not None
    return tuple(s for s in SAMPLERS if s != "cmaes" or has_cmaes)


# -- search space ----------------------------------------------------------------------------


@dataclass
class Dim:
    """One searched key: ``kind`` is ``float``, ``int`` or ``categorical``."""

    key: str
    kind: str
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    choices: tuple[Any, ...] = ()
    add: bool = False  # a ``+key=`` override: the key need not exist yet

    def distribution(self) -> Any:
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "categorical":
            return CategoricalDistribution(list(self.choices))
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log)
        return FloatDistribution(float(self.low), float(self.high), log=self.log)

    def middle(self) -> Any:
        """A representative value (what the pre-flight check composes a trial with)."""
        if self.kind == "categorical":
            return self.choices[0]
        mid = math.sqrt(self.low * self.high) if self.log else (self.low + self.high) / 2
        return round(mid) if self.kind == "int" else mid

    def override(self, value: Any) -> str:
        return f"{'+' if self.add else ''}{self.key}={format_value(value)}"


def format_value(value: Any) -> str:
    """A sampled value as Hydra override text."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _space_key(key: str) -> str:
    return f"hydra.sweeper.params.{key}"


def parse_space(
    params: Mapping[str, Any] | None, arguments: Sequence[str]
) -> tuple[dict[str, Dim], list[str]]:
    """The search space (``hydra.sweeper.params`` and the command line's sweep overrides, the
    command line winning) and the fixed overrides every trial gets.

    Raises
    ------
    ConfigError
        For an override that does not parse, an empty or inverted interval, a log interval
        that does not stay above 0, an empty choice or range, or a choice of lists.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep
    from hydra.errors import OverrideParseException

    parser = OverridesParser.create()
    texts = [f"{k}={v}" for k, v in (params or {}).items()]
    space: dict[str, Dim] = {}
    fixed: list[str] = []
    for source, text in [*(("config", t) for t in texts), *(("cli", a) for a in arguments)]:
        try:
            (override,) = parser.parse_overrides([text])
        except OverrideParseException as err:
            key = _space_key(text.partition("=")[0]) if source == "config" else repr(text)
            raise ConfigError(
                key, str(err.message).strip().splitlines()[0], "Hydra's sweep syntax"
            ) from err
        key = override.get_key_element().lstrip("+~")
        where = _space_key(key) if source == "config" else key
        if not override.is_sweep_override():
            if source == "config":
                raise ConfigError(
                    where,
                    f"got {shown(override.value())}, a single value",
                    "interval(a,b), tag(log, interval(a,b)), int(interval(a,b)), choice(...), "
                    "range(...) or a,b,c",
                )
            fixed = [f for f in fixed if f.partition("=")[0].lstrip("+~") != key] + [text]
            continue
        value = override.value()
        add = override.is_add()
        if isinstance(value, IntervalSweep):
            low, high = value.start, value.end
            if not low < high:
                raise ConfigError(
                    where,
                    f"empty or inverted interval({low}, {high})",
                    "interval(a, b) with a < b",
                )
            is_log = "log" in value.tags
            if is_log and low <= 0:
                raise ConfigError(
                    where, f"log interval({low}, {high}) reaches 0 or below", "0 < a < b"
                )
            is_int = isinstance(low, int) and isinstance(high, int)
            space[key] = Dim(key, "int" if is_int else "float", low, high, is_log, add=add)
        elif isinstance(value, (ChoiceSweep, RangeSweep)):
            choices = tuple(override.sweep_iterator())
            if not choices:
                raise ConfigError(where, "an empty choice or range", "at least one value")
            bad = [c for c in choices if not isinstance(c, (str, int, float, bool, type(None)))]
            if bad:
                raise ConfigError(
                    where, f"got {shown(bad[0])} among the choices", "numbers, strings, null"
                )
            space[key] = Dim(key, "categorical", choices=choices, add=add)
        else:
            raise ConfigError(where, f"unsupported sweep {shown(text)}", "interval, choice, range")
    return space, fixed


# -- settings --------------------------------------------------------------------------------


def _choice(config: DictConfig, group: str) -> str | None:
    value = OmegaConf.select(config, f"hydra.runtime.choices.{group}", default=None)
    return None if value in (None, "null") else str(value)


def study_name(config: DictConfig) -> str:
    """``hydra.sweeper.study_name``, else ``<study>-<search config>`` (``tmaze-esn``)."""
    name = OmegaConf.select(config, "hydra.sweeper.study_name", default=None)
    if name is not None:
        return str(name)
    return f"{config.get('study', 'tmaze')}-{_choice(config, 'search') or 'search'}"


def storage_url(config: DictConfig) -> str:
    """``hydra.sweeper.storage``, else ``optuna.db`` beside the SQLite MLflow store (or in
    ``mlruns/`` when tracking is off or on a server)."""
    storage = OmegaConf.select(config, "hydra.sweeper.storage", default=None)
    if storage:
        return str(storage)
    uri = ""
    if OmegaConf.select(config, "tracking.enabled", default=False):
        uri = str(OmegaConf.select(config, "tracking.uri", default="") or "")
    path = Path("mlruns/mlflow.db")
    if uri.startswith("sqlite:///"):
        path = Path(uri[len("sqlite:///") :])
    return f"sqlite:///{path.absolute().parent / 'optuna.db'}"


def _check_settings(sweeper: DictConfig, name: str, storage: str) -> None:
    sampler = str(sweeper.get("sampler"))
    if sampler not in available_samplers():
        raise ConfigError(
            "hydra.sweeper.sampler", f"got {shown(sampler)}", ", ".join(available_samplers())
        )
    pruner = str(sweeper.get("pruner"))
    if pruner not in PRUNERS:
        raise ConfigError("hydra.sweeper.pruner", f"got {shown(pruner)}", ", ".join(PRUNERS))
    direction = str(sweeper.get("direction"))
    if direction not in DIRECTIONS:
        raise ConfigError(
            "hydra.sweeper.direction", f"got {shown(direction)}", ", ".join(DIRECTIONS)
        )
    for key, least in (("n_trials", 1), ("n_jobs", 1), ("pruner_startup_trials", 0)):
        value = sweeper.get(key, least)
        if not isinstance(value, int) or isinstance(value, bool) or value < least:
            raise ConfigError(f"hydra.sweeper.{key}", f"got {shown(value)}", f"an int >= {least}")
    if len(name) > NAME_MAX_LENGTH or name in (".", "..") or not NAME_PATTERN.fullmatch(name):
        raise ConfigError("hydra.sweeper.study_name", f"got {shown(name)}", NAME_ALLOWED)
    if "://" not in storage:
        raise ConfigError(
            "hydra.sweeper.storage",
            f"got {shown(storage)}",
            "a database URL (sqlite:///path/optuna.db, postgresql://...) or null",
        )


def _groups(config: DictConfig) -> set[str]:
    from hydra.core.global_hydra import GlobalHydra

    from tmaze.app import CONF_DIR

    groups = {p.name for p in CONF_DIR.iterdir() if p.is_dir()}
    choices = OmegaConf.select(config, "hydra.runtime.choices", default=None) or {}
    groups.update(str(k) for k in choices)
    if GlobalHydra.instance().is_initialized():
        with contextlib.suppress(Exception):
            loader = GlobalHydra.instance().config_loader()
            groups.update(loader.list_groups(""))
    return groups


_ABSENT = object()


def _check_keys(config: DictConfig, space: Mapping[str, Dim]) -> None:
    groups = _groups(config)
    for key, dim in space.items():
        if dim.add or key in groups or key.startswith("hydra."):
            continue
        if OmegaConf.select(config, key, default=_ABSENT) is _ABSENT:
            parent, _, _ = key.rpartition(".")
            node = OmegaConf.select(config, parent, default=None) if parent else config
            known = list(node.keys())[:12] if isinstance(node, DictConfig) else []
            allowed = (
                f"a key of the composed config ({parent or 'top level'}: {', '.join(map(str, known))})"
                if known
                else "a key of the composed config"
            )
            raise ConfigError(_space_key(key), "no such key in the composed config", allowed)


def trial_overrides(fixed: Sequence[str], space: Mapping[str, Dim], params: Mapping) -> list[str]:
    return [*fixed, *(dim.override(params[key]) for key, dim in space.items())]


def search_problems(config: DictConfig, arguments: Sequence[str] | None = None) -> list[str]:
    """Every problem of a search, before any trial: one line each ([] when it may start).

    Checks the sweeper's settings (sampler, pruner, direction, ``n_trials``, ``n_jobs``, the
    study name, the storage URL), the search space (syntax, intervals, keys that exist in the
    composed config), the validation rule (``protocol.split`` of the trials) and, on one
    representative trial, every check the stage's jobs make (:func:`trial_problems`).
    """
    if arguments is None:
        arguments = OmegaConf.to_container(config.hydra.overrides.task, resolve=False) or []
    sweeper = config.hydra.sweeper
    try:
        name, storage = study_name(config), storage_url(config)
        _check_settings(sweeper, name, storage)
        space, fixed = parse_space(sweeper.get("params"), list(arguments))
        if not space:
            raise ConfigError(
                "hydra.sweeper.params",
                "no searched key (neither in search=... nor on the command line)",
                "e.g. search=esn, or key=interval(a,b) on the command line",
            )
        if str(sweeper.get("sampler")) == "grid":
            cont = [k for k, d in space.items() if d.kind != "categorical"]
            if cont:
                raise ConfigError(
                    _space_key(cont[0]),
                    "an interval under sampler=grid",
                    "choice(...), range(...) or a,b,c (grid searches discrete values)",
                )
        _check_keys(config, space)
    except ConfigError as err:
        return [str(err)]
    return trial_problems(config, fixed, space)


def _compose_job(config: DictConfig, overrides: Sequence[str]) -> tuple[DictConfig, dict] | None:
    """A trial's job config as its launcher will compose it (without ``hydra``) and its group
    choices; None outside a running Hydra."""
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import open_dict

    from tmaze.app import check_hydra

    if not GlobalHydra.instance().is_initialized():
        return None
    job = GlobalHydra.instance().config_loader().load_sweep_config(config, list(overrides))
    check_hydra(job.hydra, chdir_back=False)
    choices = dict(job.hydra.runtime.choices)
    with open_dict(job):
        del job["hydra"]
    return job, choices


def trial_problems(config: DictConfig, fixed: Sequence[str], space: Mapping[str, Dim]) -> list[str]:
    """The trials' own checks, as their jobs will make them: the middle trial (every key at
    its middle) composed once — the validation rule, then every check of the stage
    (:func:`tmaze.app.check_stage`, the paper stage's cells too) — and then each searched key
    in turn at each end of its interval (each of its choices), the others at their middle,
    validated on a copy of it (a config group's option is composed): a value the stage
    refuses anywhere in the space is found before any trial runs. One line per problem."""
    import copy

    from omegaconf import open_dict

    from tmaze.app import as_config_error, check_paper_cells, check_stage
    from tmaze.products import ProductError

    stage = str(config.hydra.job.config_name)
    hydra_args = OmegaConf.to_container(config.hydra.overrides.hydra, resolve=False) or []
    searchpath = [o for o in hydra_args if o.split("=")[0].lstrip("+~") == "hydra.searchpath"]
    middle = {k: d.middle() for k, d in space.items()}
    example = trial_overrides(fixed, space, middle)
    groups = _groups(config)

    def problem(err: Exception, suffix: str = "") -> str:
        if isinstance(err, ProductError):
            return f"input: {err}{suffix}"
        bad = as_config_error(err)
        if bad is None:
            raise err
        return f"{bad}{suffix}"

    try:
        composed = _compose_job(config, example)
        if composed is None:
            return []
        base, base_choices = composed
        _check_split(config, base)
        precheck = check_paper_cells if stage == "paper" else None
        check_stage(base, stage, base_choices, [*searchpath, *example], precheck)
    except Exception as err:
        return [problem(err)]
    problems: list[str] = []
    for key, dim in space.items():
        values = dim.choices if dim.kind == "categorical" else (dim.low, dim.high)
        for value in dict.fromkeys(v for v in values if v != middle[key]):
            overrides = trial_overrides(fixed, space, {**middle, key: value})
            try:
                if key in groups:
                    job, choices = _compose_job(config, overrides) or (base, base_choices)
                else:
                    job, choices = copy.deepcopy(base), base_choices
                    with open_dict(job):
                        OmegaConf.update(job, key, value, merge=False)
                check_stage(job, stage, choices, [*searchpath, *overrides])
            except Exception as err:
                problems.append(
                    problem(err, f" (a value of the search space: {dim.override(value)})")
                )
    return problems


def _check_split(config: DictConfig, job: DictConfig) -> None:
    split = OmegaConf.select(job, "protocol.split", default=None)
    allow = bool(OmegaConf.select(config, "hydra.sweeper.allow_test", default=False))
    if split is not None and str(split) != "validation" and not allow:
        raise ConfigError(
            "protocol.split",
            f"got {shown(split)} in a search",
            "'validation' (or hydra.sweeper.allow_test=true, logged)",
        )


def _split_of(config: DictConfig, example: Sequence[str]) -> str:
    with contextlib.suppress(Exception):
        composed = _compose_job(config, example)
        if composed is not None:
            return str(OmegaConf.select(composed[0], "protocol.split", default=""))
    return str(OmegaConf.select(config, "protocol.split", default=""))


# -- the study ---------------------------------------------------------------------------------


def resumed_seed(seed: int, n_trials: int) -> int:
    """The sampler's seed for a study that already holds ``n_trials`` trials: drawn from
    ``(seed, n_trials)``, so a resumed search is reproducible and draws new values."""
    import numpy as np

    return int(np.random.SeedSequence([seed, n_trials]).generate_state(1)[0])


def make_sampler(name: str, seed: int, space: Mapping[str, Dim], parallel: bool = False) -> Any:
    """The named sampler, seeded; TPE with a constant liar when trials run side by side."""
    import optuna

    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    if name == "grid":
        grid = {k: list(d.choices) for k, d in space.items()}
        return optuna.samplers.GridSampler(grid, seed=seed)
    return optuna.samplers.TPESampler(seed=seed, constant_liar=parallel)


def make_pruner(name: str, startup_trials: int = 5) -> Any:
    """The named pruner. It acts on the values a trial's job reports as it goes
    (:func:`trial_reporter`; the paper stage: the mean success of the cells so far)."""
    import optuna

    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=startup_trials)
    if name == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner()
    return optuna.pruners.NopPruner()


class TrialReporter:
    """A running trial's intermediate values, from inside its job (another process)."""

    def __init__(self, trial: Any) -> None:
        self.trial = trial

    def report(self, value: float, step: int, last: bool = False) -> None:
        """Record ``value`` at ``step``; raise :class:`optuna.TrialPruned` when the pruner
        says the trial cannot catch up (its job then ends, the trial is PRUNED). The ``last``
        step is never pruned: no work is left to save."""
        import optuna

        self.trial.report(float(value), step)
        if not last and self.trial.should_prune():
            raise optuna.TrialPruned(
                f"trial {self.trial.number} pruned at step {step} (value {value:.4g})"
            )


def trial_reporter() -> TrialReporter | None:
    """The reporter of the trial this job runs, or None (no search, or ``pruner=none``).

    The sweeper writes, before it launches a batch, which trial each job number runs
    (``optuna_trials.json`` in the sweep folder); the job finds its own by ``hydra.job.num``.
    """
    import json

    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    hydra_cfg = HydraConfig.get()
    sweeper = hydra_cfg.sweeper
    if "tmaze_optuna_sweeper" not in str(sweeper.get("_target_", "")):
        return None
    if str(sweeper.get("pruner", "none")) == "none":
        return None
    try:
        entries = json.loads((Path(str(hydra_cfg.sweep.dir)) / TRIALS_FILE).read_text())
        entry = entries[str(hydra_cfg.job.num)]
    except (OSError, ValueError, KeyError):
        return None
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(
        study_name=entry["study"],
        storage=open_storage(entry["storage"]),
        pruner=make_pruner(str(sweeper.pruner), int(sweeper.get("pruner_startup_trials", 5))),
    )
    return TrialReporter(optuna.trial.Trial(study, int(entry["trial_id"])))


def _write_trial_map(
    sweep_dir: Path, storage: str, name: str, trials: Sequence[Any], first_job: int
) -> None:
    import json

    path = sweep_dir / TRIALS_FILE
    entries = {
        str(num): {"storage": storage, "study": name, "trial_id": t._trial_id, "number": t.number}
        for num, t in enumerate(trials, first_job)
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(entries))
    tmp.replace(path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover_interrupted(study: Any) -> int:
    """Trials left RUNNING by a search that was killed: marked FAIL (``tmaze.interrupted``)
    and enqueued again with the same values. A trial of a search still running (its process
    alive on this host) is left alone, and so is one asked on another host (a shared
    storage): that host's next search recovers it. Returns how many were recovered."""
    from optuna.trial import TrialState

    host = socket.gethostname()
    count = 0
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        pid, where = trial.user_attrs.get(ATTR_PID), trial.user_attrs.get(ATTR_HOST)
        if where is not None and where != host:
            continue
        if isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid):
            continue
        _interrupt(study, trial._trial_id, trial.params)
        count += 1
    return count


def _interrupt(study: Any, trial_id: int, params: Mapping[str, Any]) -> None:
    from optuna.trial import TrialState

    storage = study._storage
    storage.set_trial_user_attr(trial_id, ATTR_INTERRUPTED, True)
    storage.set_trial_state_values(trial_id, TrialState.FAIL)
    if params:
        study.enqueue_trial(dict(params), user_attrs={"tmaze.retry_of": trial_id})


def finished_trials(study: Any) -> list[Any]:
    """The trials that count towards ``n_trials``: COMPLETE, PRUNED, and FAIL of a job that
    failed (not those a killed search left behind, which are asked again)."""
    from optuna.trial import TrialState

    done = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
    return [
        t
        for t in study.get_trials(deepcopy=False, states=done)
        if not t.user_attrs.get(ATTR_INTERRUPTED)
    ]


def _outcome(result: Any) -> tuple[Any, float | None, str]:
    """(TrialState, value, error) of a job's :class:`hydra.core.utils.JobReturn`."""
    from hydra.core.utils import JobStatus
    from optuna.exceptions import TrialPruned
    from optuna.trial import TrialState

    value = result._return_value
    if result.status == JobStatus.COMPLETED:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return TrialState.COMPLETE, float(value), ""
        return TrialState.FAIL, None, f"the job returned {shown(value)}, not a finite number"
    if isinstance(value, TrialPruned):
        return TrialState.PRUNED, None, ""
    return TrialState.FAIL, None, f"{type(value).__name__}: {value}"


def _job_dir(result: Any, sweep_dir: Path, num: int) -> Path:
    hydra_cfg = getattr(result, "hydra_cfg", None)
    for key in ("runtime.output_dir", "hydra.runtime.output_dir"):
        with contextlib.suppress(Exception):
            found = OmegaConf.select(hydra_cfg, key, default=None)
            if found:
                return Path(str(found))
    return sweep_dir / str(num)


def _client() -> Any:
    from mlflow.tracking import MlflowClient

    return MlflowClient()


def _tag_job_run(run_id: str, trial: Any, state: str, value: float | None, params: Mapping) -> None:
    from mlflow.entities import Metric, RunTag

    from tmaze.tracking.provenance import MAX_TAG_VALUE, clip

    tags = {TAG_TRIAL: str(trial.number), TAG_STATE: state}
    if value is not None:
        tags[TAG_OBJECTIVE] = repr(value)
    tags.update({f"tmaze.trial.{k}": format_value(v) for k, v in params.items()})
    metrics = [] if value is None else [Metric("objective", value, 0, 0)]
    _client().log_batch(
        run_id, metrics=metrics, tags=[RunTag(k, clip(v, MAX_TAG_VALUE)) for k, v in tags.items()]
    )


def _tag_parent(tags: Mapping[str, str]) -> None:
    from mlflow.entities import RunTag

    from tmaze.tracking.provenance import MAX_TAG_VALUE, clip
    from tmaze.tracking.runs import PARENT_RUN_ENV

    parent = os.environ.get(PARENT_RUN_ENV)
    if not parent:
        return
    with contextlib.suppress(Exception):  # bookkeeping never stops the search
        _client().log_batch(
            parent, tags=[RunTag(k, clip(str(v), MAX_TAG_VALUE)) for k, v in tags.items()]
        )


def open_storage(url: str) -> Any:
    """The study's database; SQLite waits up to 60 s for a lock (trials of parallel jobs
    report to it while the sweeper asks and tells)."""
    import optuna
    from sqlalchemy.exc import IntegrityError, OperationalError

    kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    for attempt in range(5):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)
        except (IntegrityError, OperationalError) as err:
            # another process is creating the same new database's tables at this moment
            # (two searches or a trial's reporter starting together): they exist once it ends
            racing = isinstance(err, IntegrityError) or "already exists" in str(err)
            if not racing or attempt == 4:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def redact(url: str) -> str:
    """A storage URL without its password."""
    from tmaze.tracking.store import redact_credentials

    return redact_credentials(url)


def run_search(config: DictConfig, launcher: Any, arguments: Sequence[str]) -> Any:
    """Run (or resume) the study: ask ``n_jobs`` trials, launch them as one batch, tell their
    outcomes, until the study holds ``n_trials`` finished trials; then summarise.

    Returns the best :class:`optuna.trial.FrozenTrial` (None when no trial completed).
    """
    import optuna

    from tmaze.tracking.runs import read_run_record

    callbacks = str(OmegaConf.select(config, "hydra.callbacks", default=None) or "")
    checked = "MLflowSweepCallback" in callbacks  # it ran search_problems before its parent
    problems = [] if checked else search_problems(config, arguments)
    if problems:
        for line in problems:
            print(f"config error: {line}", file=sys.stderr)
        sys.exit(2)
    sweeper = config.hydra.sweeper
    space, fixed = parse_space(sweeper.get("params"), list(arguments))
    name, storage = study_name(config), storage_url(config)
    seed = sweeper.get("seed")
    seed = int(config.get("seed", 0) if seed is None else seed)
    parallel = int(sweeper.n_jobs) > 1
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if storage.startswith("sqlite:///"):  # tracking=off: mlruns/ may not exist yet
        with contextlib.suppress(OSError):
            Path(storage[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
    try:
        rdb = open_storage(storage)
    except Exception as err:  # an unreachable server, an unwritable file, a bad driver
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        print(
            f"search error: cannot open the study's storage {redact(storage)}: {first}; "
            "no trial was run",
            file=sys.stderr,
            flush=True,
        )
        sys.exit(1)
    study = optuna.create_study(
        study_name=name,
        storage=rdb,
        sampler=make_sampler(str(sweeper.sampler), seed, space, parallel),
        pruner=make_pruner(str(sweeper.pruner), int(sweeper.get("pruner_startup_trials", 5))),
        direction=str(sweeper.direction),
        load_if_exists=True,
    )
    if study.direction.name.lower() != str(sweeper.direction):
        print(
            f"config error: hydra.sweeper.direction: got {shown(str(sweeper.direction))}, but "
            f"study {name} {study.direction.name.lower()}s; allowed: "
            f"{study.direction.name.lower()!r}, or another hydra.sweeper.study_name",
            file=sys.stderr,
            flush=True,
        )
        sys.exit(2)
    if study.get_trials(deepcopy=False):
        # A resumed study: a sampler seeded as before would replay the same random draws
        # (TPE's start-up trials, random, grid order) and repeat finished trials.
        study.sampler = make_sampler(
            str(sweeper.sampler), resumed_seed(seed, len(study.trials)), space, parallel
        )
    recovered = recover_interrupted(study)
    before = len(finished_trials(study))
    n_trials = int(sweeper.n_trials)
    if str(sweeper.sampler) == "grid":
        n_trials = min(n_trials, math.prod(len(d.choices) for d in space.values()))
    sweep_dir = Path(str(config.hydra.sweep.dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(config, sweep_dir / "multirun.yaml")
    example = trial_overrides(fixed, space, {k: d.middle() for k, d in space.items()})
    split = _split_of(config, example)
    allow_test = bool(sweeper.get("allow_test", False))
    parent_tags = {
        TAG_STUDY: name,
        TAG_STORAGE: redact(storage),
        "tmaze.search_sampler": str(sweeper.sampler),
        "tmaze.search_pruner": str(sweeper.pruner),
        "tmaze.search_n_trials": str(n_trials),
        "tmaze.search_space": "; ".join(
            f"{k}: {d.kind}{' log' if d.log else ''} "
            + (str(list(d.choices)) if d.kind == "categorical" else f"[{d.low}, {d.high}]")
            for k, d in space.items()
        ),
        "tmaze.search_split": split,
        "tmaze.search_resumed_from": str(before),
        # the jobs this search will launch: the callback checks every one reported
        "tmaze.sweep_jobs_expected": str(max(0, n_trials - before)),
    }
    if allow_test:
        parent_tags[TAG_ALLOW_TEST] = "true"
    _tag_parent(parent_tags)
    print(
        f"search: study {name} in {redact(storage)}: {before} finished trials"
        + (f", {recovered} interrupted trials asked again" if recovered else "")
        + f"; running {max(0, n_trials - before)} more (n_trials={n_trials}, "
        f"n_jobs={sweeper.n_jobs}, sampler {sweeper.sampler}, split {split or '-'})",
        flush=True,
    )
    if n_trials <= before:
        print(
            f"search: the study already holds {before} finished trials (n_trials={n_trials}); "
            "raise hydra.sweeper.n_trials to run more",
            flush=True,
        )
    distributions = {k: d.distribution() for k, d in space.items()}
    job_idx = 0
    while (remaining := n_trials - len(finished_trials(study))) > 0:
        trials = [study.ask(distributions) for _ in range(min(int(sweeper.n_jobs), remaining))]
        told: set[int] = set()
        try:
            for trial in trials:
                trial.set_user_attr(ATTR_PID, os.getpid())
                trial.set_user_attr(ATTR_HOST, socket.gethostname())
            batch = [trial_overrides(fixed, space, t.params) for t in trials]
            _write_trial_map(sweep_dir, storage, name, trials, job_idx)
            results = launcher.launch(batch, initial_job_idx=job_idx)
            for num, (trial, result) in enumerate(zip(trials, results, strict=False), job_idx):
                state, value, error = _outcome(result)
                record = read_run_record(_job_dir(result, sweep_dir, num))
                run_id = str(record.get("run_id", ""))
                trial.set_user_attr("tmaze.job", num)
                if run_id:
                    trial.set_user_attr("tmaze.run_id", run_id)
                if error:
                    trial.set_user_attr("tmaze.error", error[:1000])
                    log.warning("trial %d failed: %s", trial.number, error)
                study.tell(trial, value, state=None if value is not None else state)
                told.add(trial.number)
                if run_id and not record.get("reused"):
                    with contextlib.suppress(Exception):
                        _tag_job_run(run_id, trial, state.name, value, trial.params)
        finally:
            for trial in trials:  # Ctrl-C, SIGTERM, a launcher that failed
                if trial.number not in told:
                    with contextlib.suppress(Exception):
                        _interrupt(study, trial._trial_id, trial.params)
        job_idx += len(trials)
    return summarise(study, space, sweep_dir, redact(storage))


# -- the summary -------------------------------------------------------------------------------


def summary_rows(study: Any, space: Mapping[str, Dim]) -> list[dict[str, Any]]:
    """One row per trial of the study (this search's and earlier ones')."""
    keys = list(space)
    for trial in study.get_trials(deepcopy=False):
        keys += [k for k in trial.params if k not in keys]
    rows = []
    for trial in study.get_trials(deepcopy=False):
        state = trial.state.name
        if trial.user_attrs.get(ATTR_INTERRUPTED):
            state = "FAIL (interrupted)"
        row: dict[str, Any] = {"trial": trial.number, "state": state}
        row.update({k: format_value(trial.params[k]) if k in trial.params else "" for k in keys})
        row["objective"] = "" if trial.value is None else repr(float(trial.value))
        row["run_id"] = trial.user_attrs.get("tmaze.run_id", "")
        rows.append(row)
    return rows


def write_summary(rows: Sequence[Mapping[str, Any]], folder: Path) -> list[Path]:
    """``search_summary.csv`` and ``.md`` of :func:`summary_rows` in ``folder``."""
    from tmaze.tracking.results import markdown_table

    if not rows:
        return []
    columns = list(rows[0])
    csv_path, md_path = folder / SUMMARY_CSV, folder / SUMMARY_MD
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    md_path.write_text(markdown_table(columns, [[r[c] for c in columns] for r in rows]))
    return [csv_path, md_path]


def history_plot(study: Any, path: Path) -> bool:
    """The objective of every completed trial and the best so far (Optuna's optimisation
    history, drawn without pyplot); False when no trial completed."""
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    if not done:
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pick = max if study.direction.name == "MAXIMIZE" else min
    best, bests = None, []
    for t in done:
        best = t.value if best is None else pick(best, t.value)
        bests.append(best)
    fig = Figure(figsize=(6.5, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot([t.number for t in done], [t.value for t in done], "o", label="objective")
    ax.step([t.number for t in done], bests, where="post", color="tab:red", label="best value")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective")
    ax.set_title(f"optimization history: {study.study_name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def importance_plot(study: Any, path: Path) -> bool:
    """Optuna's parameter importances (:func:`optuna.importance.get_param_importances`, its
    default evaluator) of the completed trials as horizontal bars, drawn without pyplot;
    False (nothing drawn) with fewer than two completed trials, no searched key that varied
    among them or one objective value for all (nothing to attribute)."""
    from optuna.importance import get_param_importances
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    varied = [
        k for k in {k for t in done for k in t.params} if len({t.params.get(k) for t in done}) > 1
    ]
    if len(done) < 2 or not varied or len({t.value for t in done}) < 2:
        return False
    try:
        importances = get_param_importances(study, params=sorted(varied))
    except (RuntimeError, ValueError) as err:  # e.g. every objective value the same
        log.info("no parameter importances: %s", err)
        return False
    if not importances:
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from tmaze.tracking.names import short_keys

    names = short_keys(importances)
    keys = sorted(importances, key=importances.get)
    fig = Figure(figsize=(6.0, 1.2 + 0.45 * len(keys)))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.barh([names[k] for k in keys], [importances[k] for k in keys], color="tab:blue")
    for i, k in enumerate(keys):
        ax.text(importances[k], i, f" {importances[k]:.2f}", va="center", fontsize=8)
    ax.set_xlim(0, 1.1)
    ax.set_xlabel("importance (Optuna's default evaluator; sums to 1)")
    ax.set_title(f"parameter importances: {study.study_name} ({len(done)} trials)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def summarise(study: Any, space: Mapping[str, Dim], sweep_dir: Path, storage: str) -> Any:
    """Write ``search_summary.csv``/``.md`` (every trial of the study, this search's and
    earlier ones') beside ``multirun.yaml``, print the best trial, tag it on the parent run
    and log the summary, the optimisation history and the parameter importances there (the
    sweep callback adds this search's own jobs: ``sweep_summary.*``)."""
    from optuna.trial import TrialState

    from tmaze.tracking.runs import PARENT_RUN_ENV

    rows = summary_rows(study, space)
    files = write_summary(rows, sweep_dir)
    for name, plot in ((HISTORY_PNG, history_plot), (IMPORTANCE_PNG, importance_plot)):
        if plot(study, sweep_dir / name):
            files.append(sweep_dir / name)
    finished = finished_trials(study)
    counts = {s: sum(t.state == s for t in finished) for s in TrialState}
    complete = [t for t in finished if t.state == TrialState.COMPLETE]
    header = (
        f"study {study.study_name}: {len(finished)} finished trials "
        f"({counts[TrialState.COMPLETE]} complete, {counts[TrialState.PRUNED]} pruned, "
        f"{counts[TrialState.FAIL]} failed); storage {storage}"
    )
    parent = os.environ.get(PARENT_RUN_ENV)
    if not complete:
        print(f"{header}\nno trial completed: no best trial", flush=True)
        return None
    best = study.best_trial
    width = max(len(k) for k in ["objective", *best.params])
    table = [
        f"best trial {best.number} (run {best.user_attrs.get('tmaze.run_id', '-')}):",
        *(f"  {k:<{width}}  {format_value(v)}" for k, v in best.params.items()),
        f"  {'objective':<{width}}  {best.value:.6g}",
    ]
    print("\n".join([header, *table, f"summary: {sweep_dir / SUMMARY_MD}"]), flush=True)
    tags = {TAG_BEST_TRIAL: str(best.number), TAG_BEST_VALUE: repr(float(best.value))}
    tags.update({f"tmaze.best.{k}": format_value(v) for k, v in best.params.items()})
    if best.user_attrs.get("tmaze.run_id"):
        tags["tmaze.best_run_id"] = str(best.user_attrs["tmaze.run_id"])
    _tag_parent(tags)
    if parent:
        with contextlib.suppress(Exception):
            from mlflow.entities import Metric

            client = _client()
            client.log_batch(parent, metrics=[Metric("best_value", float(best.value), 0, 0)])
            for path in files:
                client.log_artifact(parent, str(path), "search")
    return best
