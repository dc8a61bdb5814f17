"""MLflow tracking: one run per stage execution, controllers as pyfunc models, sweep parents.

This is the only module of the project that imports :mod:`mlflow`; it imports it inside the
functions that need it so that ``import tmaze.tracking`` stays cheap (MLflow takes seconds to
import). The pipelines use it like this::

    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "train", output_dir) as run:
        if run.reused:
            return run.metrics()["nrmse_mean"]
        ...
        run.log_metrics({"nrmse_turn": 0.1})
        run.log_controller(controller, "controller", input_example=u)

Vocabulary
----------
config hash
    :func:`config_hash` -- sha256 of the resolved composed config without the keys that do
    not change a result (``force``, ``tracking``, ``hydra``).
code version
    ``<git commit>`` when the result-affecting paths (``tmaze/``, ``pipelines/``, ``conf/``,
    ``pyproject.toml``) are clean; ``<git commit>+dirty.<sha of their diff and untracked
    files>`` when not, so a dirty tree reuses runs only of the very same uncommitted code;
    ``nogit-<tmaze version>`` outside a git checkout.
reuse
    a stage whose config hash, stage and code version match a FINISHED run of the experiment
    is not recomputed (``StageRun.reused``) unless ``force=true``.
sweep parent
    :class:`MLflowSweepCallback` opens one run per Hydra multirun and exports its id in
    :data:`PARENT_RUN_ENV`; every stage run of the sweep's jobs nests under it.

Failure semantics: an exception inside ``stage_run`` ends the run FAILED with the exception
as tags and the traceback as ``error/traceback.txt``; ``KeyboardInterrupt`` and SIGTERM end it
KILLED (MLflow's own default would be FAILED, or RUNNING forever after a SIGTERM).
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

if TYPE_CHECKING:
    import numpy as np
    from hydra.core.utils import JobReturn

log = logging.getLogger(__name__)

PARENT_RUN_ENV = "TMAZE_MLFLOW_PARENT_RUN_ID"
"""Environment variable holding the sweep parent run id; inherited by launcher workers."""

VOLATILE_KEYS = ("force", "tracking", "hydra")
"""Top-level config keys left out of :func:`config_hash`: they do not change a result."""

CODE_PATHS = ("tmaze", "pipelines", "conf", "pyproject.toml")
"""Repository paths whose content defines the code version (tests and docs do not)."""

# Tag keys. MLflow's own ``mlflow.*`` tags are left to MLflow.
TAG_STAGE = "tmaze.stage"
TAG_CONFIG_HASH = "tmaze.config_hash"
TAG_CODE_VERSION = "tmaze.code_version"
TAG_GIT_COMMIT = "tmaze.git_commit"
TAG_GIT_DIRTY = "tmaze.git_dirty"
TAG_OVERRIDES = "tmaze.overrides"
TAG_EXPERIMENT = "tmaze.experiment"
TAG_KIND = "tmaze.kind"  # stage | cell | sweep
TAG_EXC_TYPE = "tmaze.exception.type"
TAG_EXC_MESSAGE = "tmaze.exception.message"
TAG_FAILED_JOBS = "tmaze.failed_jobs"
TRACEBACK_ARTIFACT = "error/traceback.txt"

VERSIONED_PACKAGES = ("tmaze", "reservoirpy", "numpy", "scipy", "pymunk", "mlflow", "hydra-core")
BLAS_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)

# MLflow limits (mlflow/utils/validation.py, 3.x).
MAX_PARAM_VALUE = 6000
MAX_TAG_VALUE = 8000
MAX_KEY = 250
PARAMS_PER_BATCH = 100
METRICS_PER_BATCH = 1000

# Process-local record of the last top-level stage run, read by the sweep callback's
# on_job_end (same process as the job) to tell the parent which run a job produced.
_last_stage_run: dict[str, Any] = {}


# --------------------------------------------------------------------------------------------
# Store and experiment


def resolve_uri(uri: str) -> str:
    """Make a ``sqlite:///relative/path`` URI absolute against the current directory.

    Hydra 1.3 (``version_base="1.3"``) does not chdir, so the current directory is where the
    user launched the stage; an absolute URI keeps working if a job changes directory later.

    Parameters
    ----------
    uri : str
        Tracking URI from ``tracking.uri``; ``MLFLOW_TRACKING_URI`` is honoured through the
        config's ``${oc.env:...}`` interpolation, not here.

    Returns
    -------
    str
        The URI with an absolute database path (other schemes unchanged).
    """
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        path, sep, query = uri[len(prefix) :].partition("?")
        return f"{prefix}{Path(path).resolve()}{sep}{query}"
    return uri


def _sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri[len("sqlite:///") :].partition("?")[0])


@contextlib.contextmanager
def _file_lock(path: Path | None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (no-op when ``path`` is None or not POSIX).

    Several processes that are the first to open a new SQLite store collide in MLflow's schema
    migration and can leave it broken; serialising the first touch prevents that even when
    processes are started without the sweep callback.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX
        fcntl = None  # type: ignore[assignment]
    if path is None or fcntl is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


@functools.lru_cache(maxsize=32)
def _ensure_experiment(uri: str, name: str, artifact_location: str | None) -> str:
    """Create (once, under a file lock for SQLite) the store and experiment; return its id."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    db = _sqlite_path(uri)
    lock = db.with_name(db.name + ".lock") if db is not None else None
    with _file_lock(lock):
        client = MlflowClient(tracking_uri=uri)
        experiment = client.get_experiment_by_name(name)  # creates/migrates the store
        if db is not None:
            _enable_wal(db)
        if experiment is None:
            try:
                return client.create_experiment(name, artifact_location=artifact_location)
            except MlflowException:
                # Another process (server backends have no file lock) won the race.
                experiment = client.get_experiment_by_name(name)
                if experiment is None:
                    raise
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        return experiment.experiment_id


def _enable_wal(db: Path) -> None:
    """Switch a SQLite store to write-ahead logging (persistent, set once per file).

    In the default rollback-journal mode a reader blocks writers; WAL lets the eight writers of
    a parallel sweep and the readers (reuse look-ups, the UI) proceed without
    "database is locked" beyond MLflow's 20 s busy timeout.
    """
    import sqlite3

    with contextlib.closing(sqlite3.connect(db, timeout=60)) as con:
        mode = con.execute("PRAGMA journal_mode").fetchone()[0]
        if mode.lower() != "wal":
            con.execute("PRAGMA journal_mode=WAL")


def configure(tracking_cfg: Any) -> str | None:
    """Point MLflow at the configured store and make sure the experiment exists.

    Safe to call from many processes: for SQLite the first touch of the database (schema
    migration) and the experiment creation happen under a file lock; the sweep callback calls
    this once before any worker starts, so workers only find what exists.

    Parameters
    ----------
    tracking_cfg : DictConfig or TrackingConfig
        ``cfg.tracking``: ``enabled``, ``uri``, ``artifact_root``, ``experiment``.

    Returns
    -------
    str or None
        The experiment id, or None when ``tracking_cfg.enabled`` is false.
    """
    if not tracking_cfg.enabled:
        return None
    import mlflow

    uri = resolve_uri(str(tracking_cfg.uri))
    name = str(tracking_cfg.experiment)
    artifact_location = None
    if _sqlite_path(uri) is not None:
        _sqlite_path(uri).parent.mkdir(parents=True, exist_ok=True)  # type: ignore[union-attr]
        root = str(tracking_cfg.artifact_root or "mlruns/artifacts")
        artifact_location = str(Path(root).resolve() / name)
    elif tracking_cfg.artifact_root:
        artifact_location = f"{str(tracking_cfg.artifact_root).rstrip('/')}/{name}"
    mlflow.set_tracking_uri(uri)
    return _ensure_experiment(uri, name, artifact_location)


# --------------------------------------------------------------------------------------------
# Config hash, flattened params, code version


def _container(cfg: Any, drop: Sequence[str] = ()) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        data = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    else:
        data = dict(cfg)
    assert isinstance(data, dict)
    return {k: v for k, v in data.items() if k not in drop}


def config_hash(cfg: DictConfig, keys: Sequence[str] | None = None) -> str:
    """Stable hash of the resolved composed config minus :data:`VOLATILE_KEYS`.

    Parameters
    ----------
    cfg : DictConfig
        The composed config a stage received.
    keys : sequence of str, optional
        Hash only these top-level keys (e.g. ``["seed", "env", "robot", "demonstrator"]`` to
        find the dataset a train stage needs); default all but the volatile ones.

    Returns
    -------
    str
        16 hex digits of the sha256 of the canonical JSON.
    """
    data = _container(cfg, drop=VOLATILE_KEYS)
    if keys is not None:
        data = {k: data.get(k) for k in keys}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_BAD_KEY_CHARS = re.compile(r"[^/\w.\- ]")


def _key(key: str) -> str:
    """An MLflow-legal param/metric key (alphanumerics, ``_ . - / space``, ≤ 250 chars)."""
    return _BAD_KEY_CHARS.sub("_", key)[:MAX_KEY]


def _clip(value: str, limit: int) -> str:
    return value if len(value) <= limit else value[: limit - 15] + "...[truncated]"


def flatten_config(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Every leaf of a config as ``{"dotted.key": "value"}``, within MLflow's limits.

    Mappings recurse; a list is one leaf, its JSON (a swept list reads better whole than as
    ``key.0``, ``key.1``); values are clipped to 6000 characters.

    Parameters
    ----------
    cfg : DictConfig or Mapping
        The composed config (the ``hydra`` node, if any, is skipped).
    prefix : str
        Prepended to every key.

    Returns
    -------
    dict of str to str
    """
    out: dict[str, str] = {}

    def walk(node: Any, path: str) -> None:
        if isinstance(node, Mapping):
            if not node and path:
                out[_key(path)] = "{}"
            for k, v in node.items():
                walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(node, (list, tuple)):
            out[_key(path)] = _clip(json.dumps(node, default=str), MAX_PARAM_VALUE)
        else:
            out[_key(path)] = _clip(str(node), MAX_PARAM_VALUE)

    data = _container(cfg, drop=("hydra",)) if not isinstance(cfg, Mapping) or cfg else {}
    walk(data, prefix)
    return out


def _git(root: Path, *args: str) -> bytes:
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, check=True, timeout=30
    ).stdout


@functools.lru_cache(maxsize=1)
def code_version() -> tuple[str, bool, str]:
    """The git commit, dirty flag and code version of the checkout ``tmaze`` runs from.

    Returns
    -------
    commit : str
        ``git rev-parse HEAD``, or ``"unknown"`` outside a git checkout.
    dirty : bool
        Whether :data:`CODE_PATHS` differ from the commit (tracked changes or untracked files).
    version : str
        See the module docstring; equal versions mean the same code produced a run.
    """
    from importlib.metadata import version as pkg_version

    root = Path(__file__).resolve().parents[1]
    try:
        commit = _git(root, "rev-parse", "HEAD").decode().strip()
        diff = _git(root, "diff", "HEAD", "--binary", "--", *CODE_PATHS)
        untracked = [
            p
            for p in _git(
                root, "ls-files", "--others", "--exclude-standard", "-z", "--", *CODE_PATHS
            ).split(b"\0")
            if p
        ]
    except (OSError, subprocess.SubprocessError):
        return "unknown", False, f"nogit-{pkg_version('tmaze')}"
    if not diff and not untracked:
        return commit, False, commit
    digest = hashlib.sha256(diff)
    for rel in sorted(untracked):
        digest.update(rel + b"\0")
        with contextlib.suppress(OSError):
            digest.update((root / rel.decode()).read_bytes())
    return commit, True, f"{commit}+dirty.{digest.hexdigest()[:12]}"


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that change results, as ``tmaze.version.<pkg>`` tags."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[f"tmaze.version.{name}"] = version(name)
        except PackageNotFoundError:
            out[f"tmaze.version.{name}"] = "missing"
    return out


def _hydra_overrides() -> list[str] | None:
    """The task overrides of the running Hydra job, or None outside Hydra."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return None
        return list(HydraConfig.get().overrides.task)
    except Exception:  # a broken Hydra state must not stop tracking
        return None


def _base_tags() -> dict[str, str]:
    commit, dirty, version = code_version()
    return {
        TAG_GIT_COMMIT: commit,
        TAG_GIT_DIRTY: str(dirty).lower(),
        TAG_CODE_VERSION: version,
        **package_versions(),
    }


# --------------------------------------------------------------------------------------------
# Run lifecycle helpers


class _Terminated(SystemExit):
    """Raised by the SIGTERM handler so the run is ended KILLED on the way out."""


def _exit_status(exc: BaseException | None) -> str:
    if exc is None:
        return "FINISHED"
    if isinstance(exc, (KeyboardInterrupt, _Terminated)):
        return "KILLED"
    if isinstance(exc, SystemExit) and exc.code in (0, None):
        return "FINISHED"
    return "FAILED"


def _record_exception(run_id: str, exc: BaseException) -> None:
    """Tag the exception and log its traceback; never raises (the original error matters)."""
    from mlflow.tracking import MlflowClient

    try:
        client = MlflowClient()
        client.set_tag(run_id, TAG_EXC_TYPE, type(exc).__name__)
        client.set_tag(run_id, TAG_EXC_MESSAGE, _clip(str(exc), MAX_TAG_VALUE))
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        client.log_text(run_id, text, TRACEBACK_ARTIFACT)
    except Exception:
        log.exception("could not record the exception on MLflow run %s", run_id)


def _end_run(run_id: str, status: str) -> None:
    """End ``run_id`` (and any run left open above it on the fluent stack) with ``status``."""
    import mlflow
    from mlflow.tracking import MlflowClient

    try:
        while (active := mlflow.active_run()) is not None:
            mlflow.end_run(status)
            if active.info.run_id == run_id:
                return
        MlflowClient().set_terminated(run_id, status)  # not on the stack (e.g. started elsewhere)
    except Exception:
        log.exception("could not end MLflow run %s as %s", run_id, status)


@contextlib.contextmanager
def _sigterm_ends_runs() -> Iterator[None]:
    """While active, SIGTERM raises :class:`_Terminated` so open runs end KILLED, then exit."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be installed from the main thread
        return

    def handler(signum: int, frame: Any) -> None:
        raise _Terminated(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _run_scope(run_id: str) -> Iterator[None]:
    """End ``run_id`` FINISHED / FAILED (exception recorded) / KILLED and re-raise."""
    try:
        yield
    except BaseException as exc:
        status = _exit_status(exc)
        if status == "FAILED":
            _record_exception(run_id, exc)
        elif status == "KILLED":
            with contextlib.suppress(Exception):
                from mlflow.tracking import MlflowClient

                MlflowClient().set_tag(run_id, TAG_EXC_TYPE, type(exc).__name__)
        _end_run(run_id, status)
        raise
    else:
        _end_run(run_id, "FINISHED")


def _log_params(run_id: str, params: Mapping[str, str]) -> None:
    from mlflow.entities import Param
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    items = [Param(k, v) for k, v in params.items()]
    for i in range(0, len(items), PARAMS_PER_BATCH):
        client.log_batch(run_id, params=items[i : i + PARAMS_PER_BATCH])


def _find_runs(
    experiment_ids: Sequence[str], filters: Mapping[str, str], max_results: int = 1
) -> list[Any]:
    from mlflow.tracking import MlflowClient

    clauses = ["attributes.status = 'FINISHED'"]
    clauses += [f"tags.`{k}` = '{v}'" for k, v in filters.items()]
    return MlflowClient().search_runs(
        experiment_ids=list(experiment_ids),
        filter_string=" and ".join(clauses),
        order_by=["attributes.start_time DESC"],
        max_results=max_results,
    )


# --------------------------------------------------------------------------------------------
# StageRun


@dataclass
class StageRun:
    """Handle on one stage's MLflow run, yielded by :func:`stage_run`.

    Attributes
    ----------
    run_id : str or None
        The MLflow run id; None when tracking is disabled.
    reused : bool
        True when a finished run with the same config hash and code version was found: the
        stage should not recompute, and ``run_id`` is that earlier run (read with
        :meth:`metrics` / :meth:`artifact_path`; logging methods do nothing).
    experiment_id : str or None
        Experiment of the run.
    """

    run_id: str | None
    reused: bool = False
    experiment_id: str | None = None
    _live: bool = field(default=False, repr=False)

    def _writable(self, what: str) -> bool:
        if self._live:
            return True
        if self.reused:
            log.warning("%s ignored: run %s is reused, not recomputed", what, self.run_id)
        return False

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log scalar metrics (keys sanitised to MLflow's rules; batched by 1000).

        Parameters
        ----------
        metrics : mapping of str to float
        step : int, optional
            Step of the metric history (e.g. a reservoir index); default 0.
        """
        if not self._writable("log_metrics"):
            return
        from mlflow.entities import Metric
        from mlflow.tracking import MlflowClient

        now = int(time.time() * 1000)
        items = [Metric(_key(k), float(v), now, step or 0) for k, v in metrics.items()]
        client = MlflowClient()
        for i in range(0, len(items), METRICS_PER_BATCH):
            client.log_batch(self.run_id, metrics=items[i : i + METRICS_PER_BATCH])

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log extra params (nested mappings flattened to dotted keys)."""
        if self._writable("log_params"):
            _log_params(self.run_id, flatten_config(dict(params)))  # type: ignore[arg-type]

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified, clipped to 8000 characters)."""
        if not self._writable("set_tags"):
            return
        from mlflow.entities import RunTag
        from mlflow.tracking import MlflowClient

        items = [RunTag(k, _clip(str(v), MAX_TAG_VALUE)) for k, v in tags.items()]
        for i in range(0, len(items), PARAMS_PER_BATCH):
            MlflowClient().log_batch(self.run_id, tags=items[i : i + PARAMS_PER_BATCH])

    def log_artifacts(self, path: Path | str, artifact_path: str | None = None) -> None:
        """Log a file or a directory's contents under ``artifact_path`` of the run."""
        if not self._writable("log_artifacts"):
            return
        from mlflow.tracking import MlflowClient

        path = Path(path)
        if path.is_dir():
            MlflowClient().log_artifacts(self.run_id, str(path), artifact_path)
        else:
            MlflowClient().log_artifact(self.run_id, str(path), artifact_path)

    def log_table(self, rows: Sequence[Mapping[str, Any]], artifact_file: str) -> None:
        """Log rows as an MLflow table (comparable across runs in the UI's Evaluation view).

        Parameters
        ----------
        rows : sequence of mapping
            One dict per row; keys become columns.
        artifact_file : str
            Run-relative ``.json`` path, e.g. ``"tables/success.json"``.
        """
        if not self._writable("log_table"):
            return
        import pandas as pd
        from mlflow.tracking import MlflowClient

        if not artifact_file.endswith(".json"):
            artifact_file += ".json"
        MlflowClient().log_table(self.run_id, pd.DataFrame(list(rows)), artifact_file)

    def log_controller(self, controller: Any, name: str, input_example: np.ndarray) -> str | None:
        """Log a trained controller as an MLflow pyfunc model; return its model URI.

        Parameters
        ----------
        controller : tmaze.models.controller.Controller
            Anything with ``run(u: (T, n_inputs)) -> (T, 2)`` that resets first; it is
            cloudpickled as the artifact ``controller.pkl`` of the model.
        name : str
            Model name in the run (``runs:/<run_id>/<name>`` also resolves to it).
        input_example : numpy.ndarray
            A (T, n_inputs) sensor sequence; the signature is inferred from it and the
            controller's output on it.

        Returns
        -------
        str or None
            ``models:/<model_id>`` for :func:`mlflow.pyfunc.load_model` /
            :func:`load_controller` (also set as tag ``tmaze.model_uri.<name>``).
        """
        if not self._writable("log_controller"):
            return None
        uri = _log_controller_model(self.run_id, controller, name, input_example)  # type: ignore[arg-type]
        self.set_tags({f"tmaze.model_uri.{name}": uri})
        return uri

    def metrics(self) -> dict[str, float]:
        """The run's latest metric values (also of a reused run)."""
        if self.run_id is None:
            return {}
        from mlflow.tracking import MlflowClient

        return dict(MlflowClient().get_run(self.run_id).data.metrics)

    def params(self) -> dict[str, str]:
        """The run's params."""
        if self.run_id is None:
            return {}
        from mlflow.tracking import MlflowClient

        return dict(MlflowClient().get_run(self.run_id).data.params)

    def artifact_path(self, rel: str) -> Path:
        """Local path of the run's artifact ``rel`` (downloaded if the store is remote)."""
        if self.run_id is None:
            raise RuntimeError("tracking is disabled: this run has no artifacts")
        return download_artifact(self.run_id, rel)

    @contextlib.contextmanager
    def nested(self, name: str, params: Mapping[str, Any]) -> Iterator[StageRun]:
        """A child run of this run, e.g. one table cell of the ``paper`` stage.

        The child ends FINISHED / FAILED / KILLED like the stage run; it is never reused.

        Parameters
        ----------
        name : str
            Run name, e.g. ``"A sensors7 noise0.01"``.
        params : mapping
            The cell's parameters (nested mappings are flattened).
        """
        if not self._live:
            yield StageRun(None, reused=False, experiment_id=self.experiment_id)
            return
        import mlflow

        parent = self.run_id
        stage_tags = {}
        with contextlib.suppress(Exception):
            stage_tags = mlflow.tracking.MlflowClient().get_run(parent).data.tags
        run = mlflow.start_run(
            experiment_id=self.experiment_id,
            run_name=name,
            nested=True,
            parent_run_id=parent,
            tags={
                TAG_KIND: "cell",
                "tmaze.parent_stage": stage_tags.get(TAG_STAGE, ""),
                TAG_CONFIG_HASH: stage_tags.get(TAG_CONFIG_HASH, ""),
                **_base_tags(),
            },
        )
        child = StageRun(run.info.run_id, False, self.experiment_id, _live=True)
        with _run_scope(child.run_id):  # type: ignore[arg-type]
            _log_params(child.run_id, flatten_config(dict(params)))  # type: ignore[arg-type]
            yield child


def _hydra_dir(output_dir: Path | None) -> Path | None:
    if output_dir is None:
        return None
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized() and HydraConfig.get().output_subdir is not None:
            path = Path(output_dir) / str(HydraConfig.get().output_subdir)
            return path if path.is_dir() else None
    except Exception:
        pass
    path = Path(output_dir) / ".hydra"
    return path if path.is_dir() else None


@contextlib.contextmanager
def stage_run(cfg: DictConfig, stage: str, output_dir: Path | str | None) -> Iterator[StageRun]:
    """One MLflow run for one stage execution, or the finished run it reuses.

    On enter: the config is validated (a bad config fails before any run exists); unless
    ``cfg.force``, a FINISHED run of the experiment with the same stage, config hash and code
    version is looked up and, if found, yielded with ``reused=True``. Otherwise a run starts,
    nested under the sweep parent (:data:`PARENT_RUN_ENV`) or under an active run of this
    process, with every config leaf as a param, the Hydra overrides as param
    ``hydra.overrides`` and tag ``tmaze.overrides``, the tags stage / git commit / dirty /
    code version / config hash / package versions / experiment, and the artifacts
    ``config.yaml`` (composed, resolved) and ``.hydra/``.

    On exit: FINISHED; on an exception FAILED with tags ``tmaze.exception.type`` /
    ``.message`` and the artifact ``error/traceback.txt``, then re-raised; on
    ``KeyboardInterrupt`` or SIGTERM KILLED (SIGTERM then exits with status 143).

    Parameters
    ----------
    cfg : DictConfig
        The composed config (``cfg.tracking`` says where; ``cfg.force`` disables reuse).
    stage : str
        Stage name (``demonstrate``, ``train``, ``evaluate``, ``paper``).
    output_dir : Path or str or None
        The Hydra job's output directory (``HydraConfig.get().runtime.output_dir``).

    Yields
    ------
    StageRun
        No-op handle with ``run_id=None`` when ``cfg.tracking.enabled`` is false.
    """
    from tmaze.config import validate

    validate(cfg)
    _last_stage_run.clear()
    tracking_cfg = cfg.get("tracking")
    if tracking_cfg is None or not tracking_cfg.enabled:
        yield StageRun(None)
        return
    experiment_id = configure(tracking_cfg)
    digest = config_hash(cfg)
    base_tags = _base_tags()

    if not cfg.get("force", False):
        found = _find_runs(
            [experiment_id],  # type: ignore[list-item]
            {
                TAG_KIND: "stage",
                TAG_STAGE: stage,
                TAG_CONFIG_HASH: digest,
                TAG_CODE_VERSION: base_tags[TAG_CODE_VERSION],
            },
        )
        if found:
            run_id = found[0].info.run_id
            log.info(
                "stage %s: reusing finished MLflow run %s (force=true recomputes)", stage, run_id
            )
            _last_stage_run.update(run_id=run_id, reused=True)
            yield StageRun(run_id, reused=True, experiment_id=experiment_id)
            return

    import mlflow

    overrides = _hydra_overrides()
    experiment = cfg.get("experiment")
    tags = {
        TAG_KIND: "stage",
        TAG_STAGE: stage,
        TAG_CONFIG_HASH: digest,
        **base_tags,
        **({TAG_EXPERIMENT: experiment} if isinstance(experiment, str) else {}),
        **({TAG_OVERRIDES: _clip(" ".join(overrides), MAX_TAG_VALUE)} if overrides else {}),
    }
    parent = None
    if mlflow.active_run() is None:
        parent = os.environ.get(PARENT_RUN_ENV) or None
        if parent is not None and not _run_exists(parent):
            log.warning("%s=%s is not a run of this store; not nesting", PARENT_RUN_ENV, parent)
            parent = None
    run_name = _clip(" ".join([stage, *(overrides or [])]), MAX_KEY)
    run = mlflow.start_run(
        experiment_id=experiment_id,
        run_name=run_name,
        parent_run_id=parent,
        nested=mlflow.active_run() is not None,
        tags=tags,
    )
    run_id = run.info.run_id
    _last_stage_run.update(run_id=run_id, reused=False)
    handle = StageRun(run_id, reused=False, experiment_id=experiment_id, _live=True)
    with _sigterm_ends_runs(), _run_scope(run_id):
        params = flatten_config(cfg)
        if overrides is not None:
            params["hydra.overrides"] = _clip(" ".join(overrides), MAX_PARAM_VALUE)
        _log_params(run_id, params)
        mlflow.tracking.MlflowClient().log_text(
            run_id, OmegaConf.to_yaml(cfg, resolve=True), "config.yaml"
        )
        hydra_dir = _hydra_dir(Path(output_dir) if output_dir is not None else None)
        if hydra_dir is not None:
            handle.log_artifacts(hydra_dir, ".hydra")
        yield handle


def _run_exists(run_id: str) -> bool:
    from mlflow.tracking import MlflowClient

    try:
        MlflowClient().get_run(run_id)
    except Exception:
        return False
    return True


# --------------------------------------------------------------------------------------------
# Chaining stages


def find_latest_finished(
    stage: str,
    config_hash: str | None = None,
    experiment: str | None = None,
    tags: Mapping[str, str] | None = None,
) -> str | None:
    """Id of the latest FINISHED run of ``stage`` (optionally with a config hash / tags).

    Parameters
    ----------
    stage : str
        Value of the ``tmaze.stage`` tag.
    config_hash : str, optional
        Value of the ``tmaze.config_hash`` tag (see :func:`config_hash`).
    experiment : str, optional
        Experiment name; default every experiment of the store.
    tags : mapping, optional
        Further tag equalities, e.g. a dataset hash the demonstrate stage set.

    Returns
    -------
    str or None
        The run id, None when no run matches (or the experiment does not exist).
    """
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    if experiment is None:
        ids = [e.experiment_id for e in client.search_experiments()]
    else:
        found = client.get_experiment_by_name(experiment)
        ids = [found.experiment_id] if found is not None else []
    if not ids:
        return None
    filters = {TAG_KIND: "stage", TAG_STAGE: stage, **(tags or {})}
    if config_hash is not None:
        filters[TAG_CONFIG_HASH] = config_hash
    runs = _find_runs(ids, filters)
    return runs[0].info.run_id if runs else None


def run_tags(run_id: str) -> dict[str, str]:
    """The tags of run ``run_id``."""
    from mlflow.tracking import MlflowClient

    return dict(MlflowClient().get_run(run_id).data.tags)


def download_artifact(run_id: str, rel_path: str, dst: Path | str | None = None) -> Path:
    """Local path of artifact ``rel_path`` of ``run_id`` (copied into ``dst`` or a temp dir).

    Parameters
    ----------
    run_id : str
    rel_path : str
        Run-relative artifact path, e.g. ``"demos.npz"``.
    dst : Path or str, optional
        Directory to download into; default a fresh temporary directory.
    """
    import mlflow

    dst = Path(dst) if dst is not None else Path(tempfile.mkdtemp(prefix="tmaze-artifact-"))
    local = mlflow.artifacts.download_artifacts(
        run_id=run_id, artifact_path=rel_path, dst_path=str(dst)
    )
    return Path(local)


# --------------------------------------------------------------------------------------------
# Controllers as pyfunc models


def _pip_requirements() -> list[str]:
    """Pinned requirements of a logged controller (explicit: MLflow must not resolve them)."""
    from importlib.metadata import PackageNotFoundError, version

    reqs = []
    for name in ("mlflow", "reservoirpy", "numpy", "scipy", "cloudpickle", "pandas"):
        try:
            reqs.append(f"{name}=={version(name)}")
        except PackageNotFoundError:
            continue
    # The pickled Controller references tmaze classes: the project must be installed too.
    reqs.append("tmaze")
    return reqs


def _build_pyfunc_class() -> type:
    import mlflow.pyfunc

    class ControllerPyfunc(mlflow.pyfunc.PythonModel):
        """MLflow pyfunc wrapper of a :class:`tmaze.models.controller.Controller`.

        ``predict`` takes one sensor sequence (T, n_inputs) -- a float array or a DataFrame
        with n_inputs columns -- and returns the (T, 2) actuator commands [turn deg, speed
        d.u.]; the reservoir is reset at the start of every call, so each call is one episode.
        """

        # MLflow's type-hint validation would only warn here (predict is untyped on purpose):
        # the explicit tensor signature logged with every controller types the input.
        _skip_type_hint_validation = True

        def load_context(self, context: Any) -> None:
            import cloudpickle

            with open(context.artifacts["controller"], "rb") as handle:
                self.controller = cloudpickle.load(handle)

        def predict(self, context, model_input, params=None):  # MLflow's signature, untyped
            import numpy as np

            if hasattr(model_input, "to_numpy"):
                model_input = model_input.to_numpy(dtype=np.float64)
            u = np.asarray(model_input, dtype=np.float64)
            if u.ndim == 1:
                u = u[None, :]
            return np.asarray(self.controller.run(u), dtype=np.float64)

    ControllerPyfunc.__module__ = __name__
    ControllerPyfunc.__qualname__ = "ControllerPyfunc"
    return ControllerPyfunc


def __getattr__(name: str) -> Any:
    # PEP 562: the pyfunc class subclasses an mlflow class, so it is built on first access;
    # ``tmaze.tracking.ControllerPyfunc`` then pickles by reference like a module-level class.
    if name == "ControllerPyfunc":
        cls = _build_pyfunc_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _log_controller_model(run_id: str, controller: Any, name: str, input_example: Any) -> str:
    import cloudpickle
    import mlflow.pyfunc
    import numpy as np
    from mlflow.models import Model, infer_signature

    u = np.asarray(input_example, dtype=np.float64)
    y = np.asarray(controller.run(u), dtype=np.float64)
    signature = infer_signature(u, y)
    # MLflow warns about cloudpickled python_model objects and announces the example check at
    # every call; forty controllers a paper run would bury the progress bars
    quiet = logging.getLogger("mlflow.pyfunc")
    previous = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with tempfile.TemporaryDirectory(prefix="tmaze-controller-") as tmp:
            pkl = Path(tmp) / "controller.pkl"
            with open(pkl, "wb") as handle:
                cloudpickle.dump(controller, handle)
            info = Model.log(
                artifact_path=None,
                name=name,
                flavor=mlflow.pyfunc,
                run_id=run_id,
                python_model=sys.modules[__name__].ControllerPyfunc(),
                artifacts={"controller": str(pkl)},
                signature=signature,
                input_example=u,
                pip_requirements=_pip_requirements(),
            )
    finally:
        quiet.setLevel(previous)
    return info.model_uri


def load_controller(uri: str) -> Any:
    """Load the Controller logged by :meth:`StageRun.log_controller`.

    Parameters
    ----------
    uri : str
        ``models:/<model_id>``, ``runs:/<run_id>/<name>`` or a local model directory.

    Returns
    -------
    tmaze.models.controller.Controller
        With ``step``/``run``/``reset``, ready to drive the simulator.
    """
    import mlflow.pyfunc

    return mlflow.pyfunc.load_model(uri).unwrap_python_model().controller


# --------------------------------------------------------------------------------------------
# Hydra sweep callback


def pin_blas_threads(n: int) -> None:
    """Limit BLAS/OpenMP pools of this process to ``n`` threads (env for children + runtime).

    Environment variables only act on libraries loaded later (the launcher's workers);
    threadpoolctl also limits the pools already loaded in this process.
    """
    for var in BLAS_ENV_VARS:
        os.environ[var] = str(n)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=n)
    except ImportError:
        pass


def _parse_override(override: str) -> tuple[str, str] | None:
    key, sep, value = override.partition("=")
    if not sep:
        return None
    return key.lstrip("+~"), value


class MLflowSweepCallback(Callback):
    """Hydra callback: one MLflow parent run per multirun, each job's stage run nested in it.

    ``on_multirun_start`` (launching process, before any worker) creates the store and the
    experiment, opens the parent run and exports its id in :data:`PARENT_RUN_ENV`.
    ``on_job_start`` (in the job's process) re-exports that id (launchers that do not inherit
    the environment get it through the pickled callback) and pins BLAS threads when the job
    runs in a worker process. ``on_job_end`` records the job's status, overrides, return value
    and stage run id as ``job.<n>.*`` tags of the parent. The parent is finalised -- summary
    table ``sweep_summary.json`` (one row per job: swept values, status, metrics), plot
    ``sweep_summary.png``, status FINISHED, FAILED (``tmaze.failed_jobs`` lists them) or
    KILLED -- by ``on_multirun_end`` or, because Hydra skips that hook when a job fails, by an
    ``atexit`` hook; finalising is idempotent.

    Parameters
    ----------
    blas_threads : int or None
        Threads per worker for BLAS/OpenMP; None leaves them alone.
    summary_metrics : list of str, optional
        Metrics to plot; default every metric whose name contains ``"success"``, else
        ``left``/``right``/``overall``/``neither`` (the evaluate stage's), else the jobs'
        return values.
    """

    def __init__(
        self, blas_threads: int | None = 1, summary_metrics: Sequence[str] | None = None
    ) -> None:
        self.blas_threads = blas_threads
        self.summary_metrics = list(summary_metrics) if summary_metrics else None
        self.parent_run_id: str | None = None
        self.tracking_uri: str | None = None
        self._launcher_pid: int | None = None
        self._finalised = False
        self._interrupted = False
        self._previous_handlers: dict[int, Any] = {}

    # -- launching process ------------------------------------------------------------------

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        tracking_cfg = config.get("tracking")
        if tracking_cfg is None or not tracking_cfg.enabled:
            return
        import mlflow
        from mlflow.tracking import MlflowClient

        if self.blas_threads:
            # Before the launcher starts workers, so they inherit the limits from the start.
            for var in BLAS_ENV_VARS:
                os.environ.setdefault(var, str(self.blas_threads))
        experiment_id = configure(tracking_cfg)
        self.tracking_uri = mlflow.get_tracking_uri()
        stage = str(config.get("stage", ""))
        overrides = list(config.hydra.overrides.task)
        run = MlflowClient().create_run(
            experiment_id,
            run_name=_clip(" ".join(["sweep", stage, *overrides]), MAX_KEY),
            tags={
                TAG_KIND: "sweep",
                "tmaze.sweep_stage": stage,
                "tmaze.sweep_dir": str(config.hydra.sweep.dir),
                TAG_OVERRIDES: _clip(" ".join(overrides), MAX_TAG_VALUE),
                "tmaze.launcher": str(config.hydra.launcher.get("_target_", "")),
                **_base_tags(),
            },
        )
        self.parent_run_id = run.info.run_id
        self._launcher_pid = os.getpid()
        sweeper_params = OmegaConf.select(config, "hydra.sweeper.params")
        params = {"hydra.overrides": " ".join(overrides)}
        if sweeper_params:
            params.update(flatten_config(sweeper_params, prefix="hydra.sweeper.params"))
        _log_params(self.parent_run_id, params)
        os.environ[PARENT_RUN_ENV] = self.parent_run_id
        atexit.register(self._finalise)
        self._install_signal_handlers()
        log.info("MLflow sweep parent run %s (experiment %s)", self.parent_run_id, experiment_id)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        self._finalise()

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def on_sigint(signum: int, frame: Any) -> None:
            self._interrupted = True
            raise KeyboardInterrupt

        def on_sigterm(signum: int, frame: Any) -> None:
            self._interrupted = True
            raise _Terminated(128 + signum)

        for sig, handler in ((signal.SIGINT, on_sigint), (signal.SIGTERM, on_sigterm)):
            self._previous_handlers[sig] = signal.signal(sig, handler)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, handler in self._previous_handlers.items():
            with contextlib.suppress(Exception):
                signal.signal(sig, handler)
        self._previous_handlers.clear()

    # -- job process ------------------------------------------------------------------------

    def _in_worker(self) -> bool:
        return self._launcher_pid is not None and os.getpid() != self._launcher_pid

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        _last_stage_run.clear()  # the basic launcher runs jobs in one process
        if self.parent_run_id is None:
            return
        os.environ[PARENT_RUN_ENV] = self.parent_run_id
        if self.blas_threads and self._in_worker():
            pin_blas_threads(self.blas_threads)

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if self.parent_run_id is None:
            return
        import mlflow
        from hydra.core.utils import JobStatus
        from mlflow.entities import RunTag
        from mlflow.tracking import MlflowClient

        if self.tracking_uri:
            mlflow.set_tracking_uri(self.tracking_uri)
        num = OmegaConf.select(config, "hydra.job.num", default=0)
        prefix = f"job.{num}."
        tags = {
            "status": job_return.status.name,
            "overrides": " ".join(job_return.overrides or []),
            "run_id": _last_stage_run.get("run_id", ""),
            "reused": str(_last_stage_run.get("reused", False)).lower(),
        }
        value = job_return._return_value
        if job_return.status == JobStatus.FAILED:
            tags["error"] = f"{type(value).__name__}: {value}"
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            tags["return_value"] = repr(float(value))
        MlflowClient().log_batch(
            self.parent_run_id,
            tags=[RunTag(prefix + k, _clip(v, MAX_TAG_VALUE)) for k, v in tags.items()],
        )

    # -- finalising (launching process) ------------------------------------------------------

    def _finalise(self) -> None:
        if self._finalised or self.parent_run_id is None or os.getpid() != self._launcher_pid:
            return
        self._finalised = True
        self._restore_signal_handlers()
        with contextlib.suppress(ValueError):  # atexit: unregister is harmless when absent
            atexit.unregister(self._finalise)
        import mlflow
        from mlflow.tracking import MlflowClient

        if self.tracking_uri:
            mlflow.set_tracking_uri(self.tracking_uri)
        client = MlflowClient()
        parent = self.parent_run_id
        status = "KILLED" if self._interrupted else "FINISHED"
        jobs: list[dict[str, str]] = []
        try:
            run = client.get_run(parent)
            jobs = _jobs_from_tags(run.data.tags)
            # Children that a dead worker left RUNNING would stay RUNNING forever.
            for child in client.search_runs(
                [run.info.experiment_id],
                filter_string=f"tags.`mlflow.parentRunId` = '{parent}' "
                "and attributes.status = 'RUNNING'",
            ):
                client.set_terminated(child.info.run_id, "KILLED")
            failed = [j for j in jobs if j.get("status") != "COMPLETED"]
            if failed:
                lines = [
                    f"{j['num']}: {j.get('overrides', '')} -> {j.get('error', '')}" for j in failed
                ]
                client.set_tag(parent, TAG_FAILED_JOBS, _clip("\n".join(lines), MAX_TAG_VALUE))
                if status == "FINISHED":
                    status = "FAILED"
            rows = _summary_rows(client, jobs)
            if rows:
                import pandas as pd

                client.log_table(parent, pd.DataFrame(rows), "sweep_summary.json")
                with tempfile.TemporaryDirectory(prefix="tmaze-sweep-") as tmp:
                    png = Path(tmp) / "sweep_summary.png"
                    if _summary_plot(rows, self.summary_metrics, png):
                        client.log_artifact(parent, str(png))
            client.log_batch(parent, metrics=_count_metrics(jobs))
        except Exception:
            log.exception("could not summarise MLflow sweep run %s", parent)
            if status == "FINISHED":
                status = "FAILED"
        client.set_terminated(parent, status)
        os.environ.pop(PARENT_RUN_ENV, None)
        log.info("MLflow sweep parent run %s ended %s", parent, status)


def _jobs_from_tags(tags: Mapping[str, str]) -> list[dict[str, str]]:
    """The ``job.<n>.<field>`` tags of a sweep parent as one dict per job, by job number."""
    jobs: dict[int, dict[str, str]] = {}
    for key, value in tags.items():
        match = re.fullmatch(r"job\.(\d+)\.(\w+)", key)
        if match:
            num = int(match.group(1))
            jobs.setdefault(num, {"num": str(num)})[match.group(2)] = value
    return [jobs[n] for n in sorted(jobs)]


def _summary_rows(client: Any, jobs: Sequence[Mapping[str, str]]) -> list[dict[str, Any]]:
    """One row per job: its override values as columns, status, run id and the run's metrics."""
    rows = []
    for job in jobs:
        row: dict[str, Any] = {"job": int(job["num"])}
        for override in job.get("overrides", "").split():
            parsed = _parse_override(override)
            if parsed is not None:
                row[parsed[0]] = parsed[1]
        row["status"] = job.get("status", "")
        row["reused"] = job.get("reused", "false") == "true"
        row["run_id"] = job.get("run_id", "")
        if "return_value" in job:
            row["return_value"] = float(job["return_value"])
        if row["run_id"]:
            with contextlib.suppress(Exception):
                row.update(client.get_run(row["run_id"]).data.metrics)
        rows.append(row)
    return rows


def _summary_plot(
    rows: Sequence[Mapping[str, Any]], metrics: Sequence[str] | None, path: Path
) -> bool:
    """Grouped bars of the chosen metrics per job, labelled by the swept values; False if none."""
    if metrics is None:
        numeric = {k for r in rows for k in r if _is_number(r[k])}
        names = sorted(k for k in numeric if "success" in k)
        # The evaluate stage's cell metrics are named after the outcome (tmaze.protocol).
        names = names or [k for k in ("left", "right", "overall", "neither") if k in numeric]
        metrics = names or (["return_value"] if "return_value" in numeric else [])
    metrics = [m for m in metrics if any(_is_number(r.get(m)) for r in rows)][:8]
    if not metrics:
        return False
    # Pyplot-free Agg figure: no global backend switch in the launching process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fixed = {"job", "status", "reused", "run_id", "return_value"}
    swept = [k for k in rows[0] if k not in fixed and isinstance(rows[0][k], str)]
    swept = [k for k in swept if len({str(r.get(k)) for r in rows}) > 1] or swept
    labels = [" ".join(f"{k}={r.get(k)}" for k in swept) or f"job {r['job']}" for r in rows]
    fig = Figure(figsize=(max(6.0, 0.9 * len(rows) * max(1, len(metrics)) ** 0.5), 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(metrics)
    for i, name in enumerate(metrics):
        xs = [j + (i - (len(metrics) - 1) / 2) * width for j in range(len(rows))]
        ys = [float(r[name]) if _is_number(r.get(name)) else math.nan for r in rows]
        ax.bar(xs, ys, width=width, label=name)
    ax.set_xticks(range(len(rows)), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("value")
    ax.set_title("sweep summary")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _count_metrics(jobs: Sequence[Mapping[str, str]]) -> list[Any]:
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    counts = {
        "sweep_jobs": len(jobs),
        "sweep_jobs_failed": sum(j.get("status") != "COMPLETED" for j in jobs),
        "sweep_jobs_reused": sum(j.get("reused") == "true" for j in jobs),
    }
    return [Metric(k, float(v), now, 0) for k, v in counts.items()]
