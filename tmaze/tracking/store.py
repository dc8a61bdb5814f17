"""The MLflow store: where runs go, and opening it so that nothing is silently lost.

:func:`configure` turns ``cfg.tracking`` into a :class:`Store` and points MLflow at it. Before
MLflow touches anything it checks what a user would otherwise discover too late:

- a SQLite database that is corrupt, or missing/empty where runs were expected (the store's
  marker file or run folders in the artifact root exist), is refused with one line -- MLflow
  would create a fresh schema over it and the old runs would be unreachable;
- a SQLite store on a read-only file system is opened through a private snapshot copy, so
  finished runs can still be found and reused (``Store.read_only``; starting a new run is
  refused by :mod:`tmaze.tracking.runs`);
- a tracking server that does not answer is reported within ``SERVER_TIMEOUT_S`` seconds
  (MLflow's own retries take minutes).

The first touch of a new SQLite store (schema migration, experiment creation) happens under a
file lock: eight processes that all migrate a new database collide in MLflow 3.18
(``duplicate column name: step``) and leave it unusable.

A process opens each store once: the checks above run at the first :func:`configure` of a
store in a process, and later calls (the next trials of a sweep worker, which the joblib
launcher reuses) get the same :class:`Store` back, MLflow pointed at it again. The cache is
keyed by process, URI, experiment, artifact root, signing key variable and -- for SQLite --
the database file's identity and writability, so another URI, or a database file that was
replaced, removed, emptied or made read-only since, is opened and checked afresh.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import re
import shutil
import sqlite3
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ENV_URI = "MLFLOW_TRACKING_URI"

SERVER_TIMEOUT_S = 5.0
"""[s] how long a tracking server gets to answer its health check."""

EXPERIMENT_DESCRIPTION = (
    "tmaze: reservoir-computing robot control on the road sign problem (Antonelo et al., "
    "ICRA 2008). One run per stage execution (tag tmaze.stage: demonstrate, train, evaluate, "
    "paper); paper runs have one nested run per table cell (tmaze.kind=cell); every Hydra "
    "multirun has a parent run (tmaze.kind=sweep) with a summary table. Each trained "
    "(env, sensors) controller set is one logged model named <env>-s<sensors>-<model>-<run>, "
    "its reservoirs chosen at load or predict time. See docs/tracking.md."
)
NOTE_TAG = "mlflow.note.content"
"""MLflow's description tag, shown on run and experiment pages."""

VIEW_TAG = "mlflow.sharedViewState."
"""Experiment tag prefix of a saved runs-table view of MLflow's UI (its "Share" button)."""
DEFAULT_VIEW = "tmaze"
"""The experiment's view: the cell axes and success columns beside every run."""
CELL_COLUMNS = (
    "params.`env.name`",
    "params.`robot.n_sensors`",
    "params.`evaluator.sensor_noise`",
    "params.`model.name`",
    "params.`hydra.overrides`",
)
SUCCESS_COLUMNS = (
    "metrics.`success_left`",
    "metrics.`success_right`",
    "metrics.`success_overall`",
    "metrics.`success_mean`",
    "metrics.`nrmse_turn`",
)


UI_MODE = "workflowType=machine_learning"
"""The query that opens MLflow 3's UI in its "Model training" mode, where runs, their
params, metrics and datasets are listed; without it the UI opens in "GenAI apps & agents"
mode, which shows traces, not these runs (read from the UI bundle of MLflow 3.18: the
``workflowType`` search param, ``genai`` or ``machine_learning``)."""
UI_MODE_HINT = (
    'the links open the UI in "Model training" mode; if it shows "GenAI apps & agents", '
    'switch the UI to "Model training" (the switch at the top of the side bar)'
)
"""What a stage prints under its links."""


def view_state(columns: Sequence[str], search: str = "", order_by: str = "") -> str:
    """A saved runs-table view (JSON, as the UI's Share button stores it)."""
    state: dict[str, Any] = {
        "selectedColumns": ["attributes.`Models`", "attributes.`Dataset`", *columns]
    }
    if search:
        state["searchFilter"] = search
    if order_by:  # sorted by anything but the date, the UI lists nested runs flat
        state.update(orderByKey=order_by, orderByAsc=True)
    return json.dumps(state)


# MLflow's HTTP client retries 7 times with exponential back-off (minutes in total) before a
# server that went away mid-run is reported; a few retries are enough on a LAN.
_HTTP_RETRIES = "3"


class StoreError(RuntimeError):
    """The tracking store cannot be used as configured (one line, naming the store)."""


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` (or what caused it) is a full disk: ``ENOSPC``/``EDQUOT``, or SQLite's
    "database or disk is full" as MLflow and SQLAlchemy wrap it."""
    import errno

    seen: set[int] = set()
    cause: BaseException | None = err
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, OSError) and cause.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        text = str(cause)
        if "disk is full" in text or "No space left on device" in text:
            return True
        cause = cause.__cause__ or cause.__context__
    return False


def _no_space(folder: Path) -> bool:
    """Whether the file system holding ``folder`` has no block left for this user."""
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        return os.statvfs(folder).f_bavail == 0
    except OSError:
        return False


def disk_full_error(where: Path | str, err: BaseException) -> StoreError:
    """The store's one line for a full disk: the store is not called corrupt."""
    lines = str(err).strip().splitlines()
    reason = lines[0] if lines else type(err).__name__
    return StoreError(
        f"{where}: the disk is full ({reason}); the store is intact and was not changed -- "
        "free space on its file system and run again"
    )


@dataclass(frozen=True)
class Store:
    """A configured tracking store and experiment.

    Attributes
    ----------
    uri : str
        What MLflow is pointed at (absolute; for a read-only SQLite store, the snapshot).
    display_uri : str
        The configured URI with credentials removed: what to print and to record.
    experiment : str
        Experiment name (``cfg.tracking.experiment``).
    experiment_id : str
    read_only : bool
        True when the store's files cannot be written: finished runs can be reused, no new
        run can be started.
    sign_key_env : str or None
        ``tracking.sign_key_env``: the environment variable holding the products' signing key.
    """

    uri: str
    display_uri: str
    experiment: str
    experiment_id: str
    read_only: bool = False
    sign_key_env: str | None = None

    def ui_command(self) -> str:
        """The shell command that opens this store in MLflow's UI."""
        if sqlite_path(self.display_uri) is not None:
            return f"mlflow ui --backend-store-uri {self.display_uri}"
        return f"open {self.display_uri}"

    def _ui(self, base: str) -> str:
        root = base if sqlite_path(self.display_uri) is not None else self.display_uri
        return f"{root.rstrip('/')}/#/experiments/{self.experiment_id}"

    def run_url(self, run_id: str, base: str = "http://127.0.0.1:5000") -> str:
        """URL of a run's page in the UI (``base`` is the ``mlflow ui`` address), in its
        "Model training" mode (:data:`UI_MODE`)."""
        return f"{self._ui(base)}/runs/{run_id}?{UI_MODE}"

    def view_url(self, view: str = DEFAULT_VIEW, base: str = "http://127.0.0.1:5000") -> str:
        """URL of the runs table in a saved view (:data:`DEFAULT_VIEW`, a sweep's), in the
        UI's "Model training" mode (:data:`UI_MODE`)."""
        return f"{self._ui(base)}/runs?viewStateShareKey={view}&{UI_MODE}"


# --------------------------------------------------------------------------------------------
# URIs and credentials

_USERINFO = re.compile(r"(?P<scheme>\b[A-Za-z][A-Za-z0-9+.\-]*://)[^/@\s'\"]+@")
_SECRET_QUERY = re.compile(r"(?i)\b(password|passwd|pwd|token|secret|api_key)=([^&\s'\"]+)")


def redact_credentials(text: str) -> str:
    """``text`` with the user:password part of every URI and secret query values masked.

    Applied to everything the project records (params, tags, ``config.yaml``, ``.hydra/``,
    run names, console lines): credentials belong in the environment
    (``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD``), never in a run.
    """
    return _SECRET_QUERY.sub(r"\1=***", _USERINFO.sub(r"\g<scheme>***@", text))


def resolve_uri(uri: str) -> str:
    """Make a ``sqlite:///relative/path`` URI absolute against the current directory.

    Hydra 1.3 (``version_base="1.3"``) does not chdir, so the current directory is where the
    user launched the stage; an absolute URI keeps working if a job changes directory later.
    Other schemes are returned unchanged.
    """
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        path, sep, query = uri[len(prefix) :].partition("?")
        return f"{prefix}{Path(path).resolve()}{sep}{query}"
    return uri


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, None for other stores."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri[len("sqlite:///") :].partition("?")[0])


def _marker(db: Path) -> Path:
    return db.with_name(f".{db.name}.tmaze")


@contextlib.contextmanager
def file_lock(path: Path | None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (no-op when ``path`` is None or not POSIX)."""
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


# --------------------------------------------------------------------------------------------
# SQLite integrity


def _held_runs(db: Path, artifacts: Path) -> str | None:
    """Why runs are expected in ``db`` (its marker, or run folders under ``artifacts``)."""
    if _marker(db).exists():
        return f"its marker {_marker(db).name} exists"
    if artifacts.is_dir():
        for experiment in artifacts.iterdir():
            if experiment.is_dir():
                for entry in experiment.iterdir():
                    if entry.is_dir() and re.fullmatch(r"[0-9a-f]{32}", entry.name):
                        return f"{artifacts} holds run folders ({experiment.name}/{entry.name})"
    return None


def _writable(db: Path) -> bool:
    folder = db.parent
    while (
        not folder.exists() and folder != folder.parent
    ):  # a new store: the folder to create it in
        folder = folder.parent
    return os.access(folder, os.W_OK) and (not db.exists() or os.access(db, os.W_OK))


def check_sqlite(db: Path, artifacts: Path) -> None:
    """Refuse a corrupt database, or a missing/empty one where runs were expected.

    Parameters
    ----------
    db : Path
        The SQLite file (it may not exist yet: a new store).
    artifacts : Path
        The store's artifact root; run folders there mean a database held them.

    Raises
    ------
    StoreError
        One line naming the file, what is wrong and what to do.
    """
    fresh = not db.exists() or db.stat().st_size == 0
    tables: set[str] = set()
    if not fresh:
        try:
            with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
                problems = [r[0] for r in con.execute("PRAGMA quick_check").fetchall()]
                tables = {
                    r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
        except sqlite3.DatabaseError as err:
            if is_disk_full(err) or _no_space(db.parent):
                raise disk_full_error(db, err) from None
            if isinstance(err, sqlite3.OperationalError):  # I/O, locking, permissions
                raise StoreError(
                    f"{db}: cannot be read now ({err}); it was not changed -- check the disk "
                    "and its permissions and run again"
                ) from None
            raise StoreError(
                f"{db}: not a readable SQLite database ({err}); refusing to open it -- restore "
                f"it from a backup or move it aside to start a new store"
            ) from None
        if problems != ["ok"]:
            raise StoreError(
                f"{db}: the database is corrupt ({problems[0]}); refusing to open it -- restore "
                f"it from a backup or move it aside to start a new store"
            )
    if fresh or not {"experiments", "runs"} <= tables:
        reason = _held_runs(db, artifacts)
        if reason is not None:
            state = "missing" if not db.exists() else "empty"
            raise StoreError(
                f"{db}: the database is {state} but {reason}; refusing to start a new store "
                f"over those runs -- restore the file, or remove {db.parent} to start afresh"
            )


def _snapshot(db: Path) -> Path:
    """Copy a read-only database (and its write-ahead log) into a private temp folder."""
    folder = Path(tempfile.mkdtemp(prefix="tmaze-readonly-store-"))
    for suffix in ("", "-wal"):
        source = db.with_name(db.name + suffix)
        if source.exists():
            shutil.copyfile(source, folder / source.name)
    return folder / db.name


def _enable_wal(db: Path) -> None:
    """Switch a SQLite store to write-ahead logging (persistent, set once per file).

    In the default rollback-journal mode a reader blocks writers; WAL lets the writers of a
    parallel sweep and the readers (reuse look-ups, the UI) proceed without
    "database is locked" beyond MLflow's 20 s busy timeout.
    """
    with contextlib.closing(sqlite3.connect(db, timeout=60)) as con:
        mode = con.execute("PRAGMA journal_mode").fetchone()[0]
        if mode.lower() != "wal":
            con.execute("PRAGMA journal_mode=WAL")


# --------------------------------------------------------------------------------------------
# Servers


def check_server(uri: str, timeout: float = SERVER_TIMEOUT_S) -> None:
    """Raise :class:`StoreError` unless an HTTP(S) tracking server answers within ``timeout``."""
    parts = urllib.parse.urlsplit(uri)
    netloc = parts.netloc.rpartition("@")[2]  # credentials are MLflow's business, not /health's
    url = urllib.parse.urlunsplit(
        (parts.scheme, netloc, parts.path.rstrip("/") + "/health", "", "")
    )
    try:
        with urllib.request.urlopen(url, timeout=timeout):
            return
    except urllib.error.HTTPError:
        return  # something answers (a proxy, an auth layer); MLflow reports the rest
    except (OSError, ValueError) as err:
        reason = getattr(err, "reason", err)
        raise StoreError(
            f"tracking.uri {redact_credentials(uri)}: no MLflow server answers ({reason}); start "
            f"one (docs/tracking.md) or choose tracking=sqlite or tracking=off"
        ) from None


# --------------------------------------------------------------------------------------------
# configure


def _quiet_mlflow() -> None:
    """No MLflow progress bars, schema-migration chatter or minute-long HTTP retries."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", _HTTP_RETRIES)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    # it logs the traceback of every database error it then raises: the caller reports those
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)


@functools.lru_cache(maxsize=32)
def _ensure_experiment(uri: str, name: str, artifact_location: str | None, read_only: bool) -> str:
    """Create (once, under a file lock for SQLite) the store and experiment; return its id."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    db = sqlite_path(uri)
    lock = db.with_name(db.name + ".lock") if db is not None else None
    with file_lock(lock):
        client = MlflowClient(tracking_uri=uri)
        experiment = client.get_experiment_by_name(name)  # creates/migrates a new store
        if read_only:
            if experiment is None or experiment.lifecycle_stage == "deleted":
                raise StoreError(f"the read-only store {uri} has no experiment {name!r}")
            return experiment.experiment_id
        if db is not None:
            _enable_wal(db)
            if not _marker(db).exists():
                stamp = {"database": db.name, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
                _marker(db).write_text(json.dumps(stamp) + "\n")
        if experiment is None:
            try:
                return client.create_experiment(
                    name,
                    artifact_location=artifact_location,
                    tags={
                        NOTE_TAG: EXPERIMENT_DESCRIPTION,
                        VIEW_TAG + DEFAULT_VIEW: view_state([*CELL_COLUMNS, *SUCCESS_COLUMNS]),
                    },
                )
            except MlflowException:
                # Another process (server backends have no file lock) won the race.
                experiment = client.get_experiment_by_name(name)
                if experiment is None:
                    raise
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        for key, value in (
            (NOTE_TAG, EXPERIMENT_DESCRIPTION),
            (VIEW_TAG + DEFAULT_VIEW, view_state([*CELL_COLUMNS, *SUCCESS_COLUMNS])),
        ):
            if key not in experiment.tags:
                client.set_experiment_tag(experiment.experiment_id, key, value)
        return experiment.experiment_id


_OPENED: dict[tuple[Any, ...], Store] = {}
"""The stores this process has checked and opened, by :func:`_opened_key`."""


def _opened_key(uri: str, name: str, root: str, sign_key_env: str | None) -> tuple[Any, ...]:
    """What must not have changed for a store this process opened to be used unchecked: the
    process (a forked child opens its own), the configuration and, for SQLite, the database
    file (device and inode, whether it is empty, whether it can be written)."""
    db = sqlite_path(uri)
    identity: tuple[Any, ...] | None = None
    if db is not None:
        try:
            st = db.stat()
        except OSError:
            identity = ("missing",)
        else:
            identity = (st.st_dev, st.st_ino, st.st_size == 0, _writable(db))
    return (os.getpid(), uri, name, root, sign_key_env, identity)


def forget_opened_stores() -> None:
    """Make the next :func:`configure` of every store check it again, as a new process
    would (for tests that damage a store in place after opening it)."""
    _OPENED.clear()
    _ensure_experiment.cache_clear()


def _point_mlflow(uri: str) -> None:
    """Point MLflow at ``uri`` in this process only."""
    import mlflow

    previous = os.environ.get(ENV_URI)
    mlflow.set_tracking_uri(uri)
    # MLflow exports the URI in MLFLOW_TRACKING_URI for child processes; that variable is the
    # user's choice of store (tracking=default reads it), so it keeps what the user set
    if previous is None:
        os.environ.pop(ENV_URI, None)
    else:
        os.environ[ENV_URI] = previous


def configure(tracking_cfg: Any) -> Store | None:
    """Check the configured store, point MLflow at it and make sure the experiment exists.

    Safe to call from many processes (see the module docstring); the sweep callback calls it
    once before any worker starts, so workers only find what exists. A store is checked
    once per process: calling again with the same configuration, while its database file
    is the same, returns the same :class:`Store` (MLflow pointed at it again).

    Parameters
    ----------
    tracking_cfg : DictConfig or TrackingConfig
        ``cfg.tracking``: ``enabled``, ``uri``, ``artifact_root``, ``experiment``.
        ``artifact_root`` is where a SQLite store keeps artifacts (relative to the launch
        directory; empty: ``artifacts/`` beside the database); for a server it applies only
        as a URI (``s3://...``), else the server decides.

    Returns
    -------
    Store or None
        None when ``tracking_cfg.enabled`` is false.

    Raises
    ------
    StoreError
        Corrupt or unexpectedly empty SQLite store, unreachable server, read-only store
        without the experiment.
    """
    if not tracking_cfg.enabled:
        return None
    _quiet_mlflow()
    configured = resolve_uri(str(tracking_cfg.uri))
    name = str(tracking_cfg.experiment)
    root = str(tracking_cfg.artifact_root or "")
    sign_key_env = tracking_cfg.get("sign_key_env") if hasattr(tracking_cfg, "get") else None
    sign_key_env = str(sign_key_env) if sign_key_env else None
    opened = _OPENED.get(_opened_key(configured, name, root, sign_key_env))
    if opened is not None:
        _point_mlflow(opened.uri)
        return opened
    store = _open(configured, name, root, sign_key_env)
    # keyed as it is now: opening a new SQLite store created its database file
    _OPENED[_opened_key(configured, name, root, sign_key_env)] = store
    return store


def _open(configured: str, name: str, root: str, sign_key_env: str | None) -> Store:
    """:func:`configure` of a store this process has not opened: every check."""
    uri, artifact_location, read_only = configured, None, False
    db = sqlite_path(configured)
    if db is not None:
        artifacts = Path(root).resolve() if root else db.parent / "artifacts"
        artifact_location = str(artifacts / name)
        read_only = not _writable(db)
        if read_only:
            if not db.exists():
                raise StoreError(f"{db}: no database, and its folder is read-only")
            db = _snapshot(db)
            uri = f"sqlite:///{db}"
        check_sqlite(db, artifacts)
        if not read_only:
            try:
                db.parent.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                if is_disk_full(err):
                    raise disk_full_error(db.parent, err) from None
                raise StoreError(
                    f"tracking.uri sqlite:///{db}: cannot create its folder {db.parent} "
                    f"({err.strerror or err}); choose a folder this user can write"
                ) from None
    else:
        if configured.startswith(("http://", "https://")):
            check_server(configured)
        if "://" in root:
            artifact_location = f"{root.rstrip('/')}/{name}"
    _point_mlflow(uri)
    try:
        experiment_id = _ensure_experiment(uri, name, artifact_location, read_only)
    except StoreError:
        raise
    except Exception as err:
        if is_disk_full(err):
            raise disk_full_error(redact_credentials(configured), err) from None
        from mlflow.exceptions import MlflowException

        if isinstance(err, MlflowException):  # e.g. a Databricks URI without credentials
            first = str(err.message).strip().split(". ")[0].splitlines()[0]
            raise StoreError(
                f"tracking.uri {redact_credentials(configured)}: MLflow cannot open it ({first})"
            ) from None
        raise
    return Store(uri, redact_credentials(configured), name, experiment_id, read_only, sign_key_env)
