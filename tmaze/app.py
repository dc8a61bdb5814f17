"""Entry-point plumbing shared by the stage scripts in ``pipelines/``.

:func:`stage_main` wraps ``hydra.main``: it registers the config schemas, checks every value
and every input before the stage does any work (a :class:`~tmaze.config.ConfigError`, any
error Hydra raises while composing, an unusable store or a bad upstream product becomes one
line on stderr, exit status 2 and no output directory left behind; a multirun checks every
job before launching any, :func:`check_sweep`), opens the stage's MLflow run, short-cuts a
stage whose finished run can be reused, and ends by printing the result, the output folder,
the run (and every upstream run it used, with whose it is) and the command that opens it in
the UI. :func:`compose_config` composes the same configs outside a running stage
(tests, notebooks, the gymnasium view).

Each launching process gets its own output folder: ``hydra.run.dir`` / ``hydra.sweep.dir``
end in the launch id :data:`LAUNCH_ENV` that :func:`stage_main` exports before Hydra composes
(sweep workers inherit it), so two stages started in the same second never share a folder.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import signal
import sys
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from tmaze.config import ConfigError, register_configs, shown, validate, validate_choices
from tmaze.errors import NAME_MAX_LENGTH
from tmaze.parallel import WorkerError
from tmaze.tracking.runs import Terminated, sigterm_raises
from tmaze.tracking.store import UI_MODE_HINT, is_disk_full


def _conf_dir() -> Path:
    # An installed wheel ships the configs as tmaze/conf; a checkout keeps them top-level.
    packaged = Path(__file__).resolve().parent / "conf"
    return packaged if packaged.is_dir() else Path(__file__).resolve().parents[1] / "conf"


CONF_DIR = _conf_dir()
"""The primary config directory (``conf/`` of the checkout, or ``tmaze/conf`` installed)."""

log = logging.getLogger(__name__)


#: Environment variable holding the launching process's id, the last part of its output
#: folder (``conf/<stage>.yaml``: ``hydra.run.dir``, ``hydra.sweep.dir``).
LAUNCH_ENV = "TMAZE_LAUNCH_ID"


def _pin_blas_threads() -> None:
    # Several jobs (joblib workers, cells) share two cores: one BLAS thread each is fastest.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def progress_enabled() -> bool:
    """Whether stages show progress bars: not when ``TQDM_DISABLE`` is set to a true value."""
    value = os.environ.get("TQDM_DISABLE", "").strip().lower()
    return value in ("", "0", "false", "no", "off")


@contextlib.contextmanager
def console() -> Iterator[None]:
    """Log lines and warnings are written above the progress bars, never glued onto them."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    logging.captureWarnings(True)
    try:
        with logging_redirect_tqdm():
            yield
    finally:
        logging.captureWarnings(False)


def output_dir() -> Path:
    """The Hydra run (or sweep job) directory of the running stage."""
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def task_overrides() -> list[str]:
    """The running stage's overrides that a config composed for one of its cells needs:
    the task overrides and ``hydra.searchpath`` (a user's own config folders)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    if not HydraConfig.initialized():
        return []
    overrides = HydraConfig.get().overrides
    # as written: an override's value ``${nope}`` is text here, never resolved
    hydra_args = OmegaConf.to_container(overrides.hydra, resolve=False)
    task = OmegaConf.to_container(overrides.task, resolve=False)
    searchpath = [o for o in hydra_args if o.split("=")[0].lstrip("+~") == "hydra.searchpath"]
    return [*searchpath, *task]


def _in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def launch_id() -> str:
    """A name unique to this process among the stages running on this host: its pid.

    Together with the second in the folder name it never repeats: a pid is reused only after
    its process has exited.
    """
    return str(os.getpid())


def _group_options(group: str) -> list[str]:
    """Options of a config group on the running Hydra's search path (schemas left out)."""
    from hydra.core.global_hydra import GlobalHydra

    if not GlobalHydra.instance().is_initialized():
        return []
    options = GlobalHydra.instance().config_loader().get_group_options(group)
    return [o for o in options if not o.endswith("_schema")]


#: The most keys a "no such key" error lists (a free-form mapping may hold many).
_MAX_KEYS_SHOWN = 16

#: The line of Hydra's override error that says how to add a key that does not exist.
_APPEND_HINT = "To append to your config use "


def _append_hint(err: BaseException) -> str:
    """Hydra's own hint in an override's error (``To append to your config use +x=1``), or
    ``""`` where it gives none."""
    for line in str(err).splitlines():
        if line.strip().startswith(_APPEND_HINT):
            return line.strip()
    return ""


def _schema_allowed(err: Any, hint: str = "") -> str:
    """What the schema allows where an OmegaConf error occurred: the field's type, or the
    schema's keys when the key does not exist; for a key missing from a free-form mapping
    (a model's nodes and their arguments), the keys it has and Hydra's ``hint`` how to add
    one (``To append to your config use +key=value``)."""
    import dataclasses
    import typing

    from omegaconf import DictConfig
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    schema = getattr(err, "object_type", None)
    missing = isinstance(err, (ConfigAttributeError, ConfigKeyError))
    if not dataclasses.is_dataclass(schema):
        parent = getattr(err, "parent_node", None)
        if not (missing and hint):
            return "a value of the schema's type"
        keys = [str(k) for k in parent.keys()] if isinstance(parent, DictConfig) else []
        more = ", ..." if len(keys) > _MAX_KEYS_SHOWN else ""
        where = str(getattr(err, "full_key", "") or "").rpartition(".")[0] or "the config"
        shown_keys = ", ".join(keys[:_MAX_KEYS_SHOWN]) + more
        have = f"a key {where} has ({shown_keys}), or " if keys else ""
        return f"{have}a new key added with '+' (Hydra: {hint})"
    hints = typing.get_type_hints(schema)
    if missing or err.key not in hints:
        names = ", ".join(f.name for f in dataclasses.fields(schema))
        if hint:  # Hydra's hint names the '+' form, which the schema refuses as well
            return f"one of {names} (Hydra's '{hint}' does not apply: the schema fixes the keys)"
        return f"one of {names}"
    kind = hints[err.key]
    names = {int: "an int", float: "a number", str: "a string", bool: "true or false"}
    return names.get(kind, f"a value of type {getattr(kind, '__name__', kind)}")


def as_config_error(err: BaseException) -> ConfigError | None:
    """The bad-input error ``err`` as a one-line :class:`~tmaze.config.ConfigError` naming
    the key and what is allowed; None for any other error.

    Handles a ``ConfigError`` itself, Hydra's composition errors (a missing group option, an
    override of a key that does not exist or of the wrong type, a malformed override) and
    OmegaConf's errors.
    """
    from hydra.errors import (
        ConfigCompositionException,
        MissingConfigException,
        OverrideParseException,
        SearchPathException,
    )
    from omegaconf.errors import OmegaConfBaseException

    def first(text: object) -> str:
        lines = str(text).strip().splitlines()
        return lines[0].strip() if lines else ""

    if isinstance(err, ConfigError):
        return err
    config_file = _config_file_error(err)
    if config_file is not None:
        return config_file
    if isinstance(err, SearchPathException):  # --config-dir of a folder that is not there
        return ConfigError("--config-dir", first(err), "an existing folder of config files")
    if isinstance(err, MissingConfigException):
        missing = str(err.missing_cfg_file or "")
        group = missing.rpartition("/")[0]
        options = [o for o in (err.options or []) if not o.endswith("_schema")]
        allowed = ", ".join(options) if options else "an existing config"
        return ConfigError(group or missing, f"no config {missing!r}", allowed)
    if isinstance(err, OverrideParseException):
        return ConfigError(
            f"override {err.override!r}", first(err.message), "Hydra's override grammar"
        )
    cause = err.__cause__ if isinstance(err, ConfigCompositionException) else err
    if isinstance(cause, OmegaConfBaseException):
        key = getattr(cause, "full_key", None) or "config"
        problem = first(getattr(cause, "msg", None) or cause)
        return ConfigError(key, problem, _schema_allowed(cause, _append_hint(err)))
    if isinstance(err, ConfigCompositionException):
        return ConfigError("config", first(err), "see the stage's --help")
    return _override_shape_error(err)


#: What a config file may hold: Hydra reads YAML with OmegaConf's loader.
_CONFIG_FILE_ALLOWED = (
    "YAML of plain data (spaces, not tabs, for indentation; each key once; no !! tags)"
)


def _config_file_error(err: BaseException) -> ConfigError | None:
    """A config file that YAML cannot read (a user's file on ``hydra.searchpath`` with a
    syntax error, a tab, a duplicate key, a ``!!python/...`` tag, bytes that are not UTF-8),
    anywhere in ``err``'s chain, as one line naming the file and line; else None."""
    import yaml

    seen: set[int] = set()
    cause: BaseException | None = err
    while cause is not None and id(cause) not in seen:
        seen.add(id(cause))
        if isinstance(cause, yaml.MarkedYAMLError):
            mark = cause.problem_mark or cause.context_mark
            where = f"{mark.name} line {mark.line + 1}" if mark is not None else "config file"
            problem = " ".join(str(cause.problem or cause.context or type(cause).__name__).split())
            return ConfigError(where, problem, _CONFIG_FILE_ALLOWED)
        if isinstance(cause, yaml.YAMLError):
            return ConfigError("config file", " ".join(str(cause).split()), _CONFIG_FILE_ALLOWED)
        if isinstance(cause, UnicodeDecodeError):
            return ConfigError("config file", f"not UTF-8 ({cause.reason})", "UTF-8 text")
        if isinstance(cause, RecursionError) and _raised_in(cause, "yaml."):
            return ConfigError("config file", "nested too deeply to read", _CONFIG_FILE_ALLOWED)
        cause = cause.__cause__ or cause.__context__
    return None


def _override_shape_error(err: BaseException) -> ConfigError | None:
    """An override into a config of another shape (``model.nodes.x=1`` on a user's model
    file that is a list): the bare TypeError Hydra lets out, as one line naming the
    override; else None."""
    from omegaconf.errors import OmegaConfBaseException

    frame = _frame_of(err, "_apply_overrides_to_config")
    if frame is None or isinstance(err, OmegaConfBaseException):
        return None
    if not isinstance(err, (TypeError, ValueError, KeyError, IndexError)):
        return None
    line = getattr(frame.f_locals.get("override"), "input_line", None)
    return ConfigError(
        f"override {line!r}" if line else "override",
        " ".join(str(err).split()),
        "a key the composed config has",
    )


def _raised_in(err: BaseException, module: str) -> bool:
    """Whether ``err`` passed through a frame of a module whose name starts with ``module``
    (YAML's parser: a file nested thousands deep)."""
    tb = err.__traceback__
    while tb is not None:
        if str(tb.tb_frame.f_globals.get("__name__", "")).startswith(module):
            return True
        tb = tb.tb_next
    return False


def _frame_of(err: BaseException, function: str) -> Any:
    """The frame of ``function`` that ``err`` passed through (Hydra applying the command
    line's overrides), or None."""
    tb = err.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_name == function:
            return tb.tb_frame
        tb = tb.tb_next
    return None


def check_group_overrides(args: Sequence[str]) -> None:
    """Refuse a config-group override whose value is not an option name (``experiment=1``),
    before Hydra composes (Hydra raises a bare ``ValueError`` for it).

    Raises
    ------
    ConfigError
    hydra.errors.OverrideParseException
        For an override that does not parse.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    groups = {p.name for p in CONF_DIR.iterdir() if p.is_dir() and p.name != "hydra"}
    candidates = [a for a in args if "=" in a and not a.startswith("-")]
    for override in OverridesParser.create().parse_overrides(candidates):
        if override.key_or_group not in groups or override.is_sweep_override():
            continue
        value = override.value()
        # a name longer than any file name: Hydra's look-up would raise ENAMETOOLONG
        too_long = isinstance(value, str) and len(value) > NAME_MAX_LENGTH
        if value is not None and (not isinstance(value, str) or too_long):
            options = sorted(p.stem for p in (CONF_DIR / override.key_or_group).glob("*.yaml"))
            raise ConfigError(
                override.key_or_group, f"got {shown(value)}", f"null or one of {', '.join(options)}"
            )
    for override in OverridesParser.create().parse_overrides(candidates):
        key = override.key_or_group
        if key in HYDRA_PATH_SETTINGS and not override.is_sweep_override():
            check_hydra_setting(key, override.value())


def check_hydra_flags(args: Sequence[str]) -> None:
    """Refuse Hydra's ``--experimental-rerun``: it unpickles the file it is given (a job's
    ``.hydra/config.pickle``), and data never runs code here.

    Raises
    ------
    ConfigError
    """
    for arg in args:
        if arg == "--experimental-rerun" or arg.startswith("--experimental-rerun="):
            raise ConfigError(
                "--experimental-rerun",
                "it unpickles the file it is given, so a planted file would run code",
                "rerun a job from its plain-YAML config: --config-dir <job folder>/.hydra "
                "--config-name config",
            )


def check_interpolations(stage: str, args: Sequence[str]) -> None:
    """Resolve, before Hydra makes any folder, every key the command line sets to an
    interpolation (``env.horizon=${nope}``): one that cannot be resolved is a
    :class:`ConfigError`. Costs one composition, and only when such an override is given;
    ``${hydra:...}`` values resolve only inside Hydra's run and are left to it, as is a
    command line that does not compose (Hydra reports that itself).

    Raises
    ------
    ConfigError
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    candidates = [a for a in args if "=" in a and not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(candidates)
    except Exception:
        return  # Hydra reports a malformed override itself
    keys = [
        o.key_or_group
        for o in parsed
        if not o.is_sweep_override()
        and not o.is_delete()
        and "${" in str(o.input_line).partition("=")[2]
        and "${hydra:" not in str(o.input_line)
        and not o.key_or_group.startswith("hydra")
    ]
    if not keys:
        return
    overrides = [a for a in candidates if not a.lstrip("+~").startswith("hydra.")]
    searchpath = [a for a in candidates if a.lstrip("+~").startswith("hydra.searchpath")]
    try:
        cfg = compose_config(stage, [*searchpath, *overrides])
    except Exception:
        return
    from omegaconf.errors import OmegaConfBaseException

    for key in keys:
        try:
            OmegaConf.select(cfg, key, throw_on_resolution_failure=True)
        except OmegaConfBaseException as err:  # as tmaze.config.validate words it
            first = " ".join(str(err).strip().splitlines()[0].split()) if str(err) else ""
            raise ConfigError(key, f"cannot be resolved ({first})", "a value") from None


#: Hydra settings that become paths, checked before Hydra runs (:func:`check_hydra_setting`).
HYDRA_PATH_SETTINGS = ("hydra.output_subdir", "hydra.searchpath", "hydra.job.name")


def check_hydra_setting(key: str, value: Any) -> None:
    """``hydra.output_subdir`` is null or one plain folder name (Hydra writes the job's
    config there, relative to its output folder: ``../../x`` wrote it outside);
    ``hydra.job.name`` a plain name (a file logger writes ``<job name>.log``); every
    ``hydra.searchpath`` entry is ``file://<an existing folder>`` or ``pkg://<an importable
    package>`` (Hydra skips one that is not there without a word).

    Raises
    ------
    ConfigError
    """
    import importlib.util

    from tmaze.errors import NAME_PATTERN

    if key == "hydra.job.name":
        if value is not None and not (
            isinstance(value, str) and NAME_PATTERN.fullmatch(value) and value not in (".", "..")
        ):
            raise ConfigError(
                key,
                f"got {shown(value)}: a file logger names its log after it",
                "a name of letters, digits, '_', '.' and '-'",
            )
        return
    if key == "hydra.output_subdir":
        plain = (
            isinstance(value, str) and NAME_PATTERN.fullmatch(value) and value not in (".", "..")
        )
        if value is not None and not plain:
            raise ConfigError(
                key,
                f"got {shown(value)}: Hydra writes the job's config there, inside the output folder",
                "null (no config copy) or one folder name of letters, digits, '_', '.' and '-'",
            )
        return
    entries = value if isinstance(value, (list, tuple)) else [value]
    allowed = "a list of file://<existing folder> (or its bare path) or pkg://<importable package>"
    for i, entry in enumerate(entries):
        where = f"{key}[{i}]"
        text = entry if isinstance(entry, str) else ""
        if text.startswith("file://"):
            if not Path(text[len("file://") :]).is_dir():
                raise ConfigError(where, f"got {shown(entry)}: no such folder", allowed)
        elif text.startswith("pkg://"):
            name = text[len("pkg://") :].replace("/", ".")
            try:
                found = bool(name) and importlib.util.find_spec(name) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                raise ConfigError(where, f"got {shown(entry)}: no such package", allowed)
        elif not text or "://" in text:
            raise ConfigError(where, f"got {shown(entry)}", allowed)
        elif not Path(text).is_dir():  # Hydra reads a bare path as file://
            raise ConfigError(where, f"got {shown(entry)}: no such folder", allowed)


def _discard_output_dir() -> None:
    try:
        path = output_dir()
    except Exception:  # not running under Hydra
        return
    _discard_folder(path)


def _discard_folder(path: Path) -> None:
    # Only what Hydra itself wrote is there yet; remove it so a bad config leaves nothing.
    if path.exists() and all(p.name in {".hydra"} or p.suffix == ".log" for p in path.iterdir()):
        shutil.rmtree(path)
        cwd = Path.cwd().resolve()
        for parent in path.resolve().parents:  # outputs/<stage>/ made for it alone
            if parent == cwd or cwd not in parent.parents or any(parent.iterdir()):
                break
            parent.rmdir()


def compose_config(stage: str = "demonstrate", overrides: Sequence[str] = ()) -> DictConfig:
    """Compose ``conf/<stage>.yaml`` with Hydra overrides, as the stage's entry point would.

    Works inside a running Hydra app (its search path is used) and outside one.

    Parameters
    ----------
    stage : str
        Primary config: ``demonstrate``, ``train``, ``evaluate`` or ``paper``.
    overrides : sequence of str
        e.g. ``["env=B", "robot=sensors3"]``.

    Returns
    -------
    DictConfig
        Without the ``hydra`` node; not yet validated (see :func:`tmaze.config.validate`).
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    if GlobalHydra.instance().is_initialized():
        return compose(stage, overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(stage, overrides=list(overrides))


def report(stage: str, out: Path, run: Any, result: str) -> str:
    """What a stage prints when it ends: its result, where the files are, which run holds it."""
    lines = [result, ""] if result else []
    lines.append(f"outputs:    {out}")
    if run is None or run.run_id is None:
        lines.append("MLflow:     tracking off (tracking=off): no run recorded")
    else:
        store = run.store
        how = "reused (force=true recomputes)" if run.reused else "new"
        lines.append(f"MLflow run: {run.run_id} ({how}), experiment {store.experiment}")
        if run.reused and getattr(run, "origin", ""):
            lines.append(f"reused:     {run.origin}")
        for name, upstream in (getattr(run, "upstream", None) or {}).items():
            if upstream is not None and upstream.origin:
                lines.append(f"input:      {name}: {upstream.origin}")
        lines.append(f"store:      {store.display_uri}")
        lines.append(f"open:       {store.ui_command()}   ->  {store.run_url(run.run_id)}")
        lines.append(f"all runs:   {store.view_url()}")
        lines.append(f"UI mode:    {UI_MODE_HINT}")
    return "\n".join(lines)


def _store_line(cfg: DictConfig) -> str:
    from tmaze.tracking import redact_credentials

    if not cfg.tracking.enabled:
        return "MLflow store: none (tracking=off)"
    uri = str(cfg.tracking.uri)
    source = " (from MLFLOW_TRACKING_URI)" if os.environ.get("MLFLOW_TRACKING_URI") == uri else ""
    return f"MLflow store: {redact_credentials(uri)}{source}, experiment {cfg.tracking.experiment}"


def _reused_objective(run: Any, objective: str) -> float:
    """The objective a reused run recorded; a run that records none (or not a number) is
    one line of tracking error, exit status 2 -- its results are not used."""
    from tmaze.tracking.store import StoreError

    value = run.metrics().get(objective)
    if not isinstance(value, (int, float)):
        message = (
            f"tracking error: reused run {run.run_id} records no metric {objective!r}; its "
            f"results are not used (force=true recomputes)"
        )
        print(message, file=sys.stderr)
        if _in_multirun():
            raise StoreError(message)
        sys.exit(2)
    return float(value)


FAULTS = (OSError, WorkerError, MemoryError)
"""Errors of the machine rather than of the code (a full disk, a refused connection, a
worker killed): a stage that meets one says so in one line, exit status 1, the traceback in
``<output>/traceback.txt`` (and the MLflow run's ``error/traceback.txt``)."""


def _report_fault(err: BaseException, out: Path, run: Any) -> None:
    where = out / "traceback.txt"
    try:
        where.write_text("".join(traceback.format_exception(type(err), err, err.__traceback__)))
    except OSError:
        where = None
    run_id = getattr(run, "run_id", None)
    ended = f"; MLflow run {run_id} ended FAILED" if run_id and not run.reused else ""
    trace = f"; traceback in {where}" if where is not None else ""
    if is_disk_full(err):
        what = f"error: disk full (ENOSPC): {err}"
    else:
        what = f"error: {type(err).__name__}: {err}"
    print(f"{what}{ended}{trace}", file=sys.stderr)
    err.printed = True


#: Whether the running stage's task wrapper has been entered (Hydra made its folder).
_ENTERED = [False]


def _multirun_args(args: Sequence[str]) -> bool:
    return any(a in ("-m", "--multirun") for a in args) or "hydra.mode=MULTIRUN" in args


def disk_full_line(err: OSError, when: str) -> str:
    """The one line a full disk gets: what could not be written, never "corrupt"."""
    where = f" writing {err.filename}" if getattr(err, "filename", None) else ""
    return (
        f"error: disk full (ENOSPC){where} {when}; free space on that file system and run "
        "again -- nothing else is wrong"
    )


def _report_folder_error(err: OSError, multirun: bool) -> int:
    """A failure of Hydra making or writing the output folder, before the stage: one line
    (a full disk: exit 1; an unwritable folder: a config error on ``hydra.run.dir``, exit 2),
    and the folder removed if Hydra left only its own files in it."""
    import errno

    filename = Path(str(err.filename)) if getattr(err, "filename", None) else None
    if filename is not None:
        folder = filename.parent.parent if filename.parent.name == ".hydra" else None
        if folder is not None and folder.is_dir():
            with contextlib.suppress(OSError):
                _discard_folder(folder)
    if err.errno == errno.ENOSPC:
        print(disk_full_line(err, "before the stage started"), file=sys.stderr)
        return 1
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    where = f"{filename}" if filename is not None else "the output folder"
    print(
        f"config error: {key}: cannot create or write {where} ({err.strerror or err}); "
        "allowed: a folder this user can create and write",
        file=sys.stderr,
    )
    return 2


def check_hydra(hydra_cfg: Any, chdir_back: bool = True) -> None:
    """Refuse the ``hydra.*`` settings that break the store or the folders.

    ``hydra.job.chdir=true`` runs each job inside its output folder: the relative default
    store (``sqlite:///mlruns/mlflow.db``) and every relative path would move there (a fresh
    empty store per run, no reuse, no warning). The directory is changed back first, so the
    folder Hydra made can be removed.
    """
    check_hydra_setting("hydra.output_subdir", hydra_cfg.get("output_subdir"))
    check_hydra_setting("hydra.job.name", hydra_cfg.job.get("name"))
    check_hydra_setting("hydra.searchpath", list(hydra_cfg.get("searchpath") or []))
    if hydra_cfg.job.get("chdir"):
        if chdir_back:
            with contextlib.suppress(OSError):
                os.chdir(hydra_cfg.runtime.cwd)
        raise ConfigError(
            "hydra.job.chdir",
            "got true: each job would run inside its output folder, and the relative default "
            "store (sqlite:///mlruns/mlflow.db) and relative paths with it",
            "false (the default: outputs go to hydra.run.dir, the launch directory stays)",
        )


StageTask = Callable[[DictConfig, Any, Path], float]
Precheck = Callable[[DictConfig, list[str]], None]
Covers = Callable[[DictConfig, list[str]], list[DictConfig]]
#: ``prestart(cfg, overrides, out, cells) -> work``: work started before the stage's run opens
#: (``work.cancel()`` stops it), handed to the task as ``started=work``.
Prestart = Callable[[DictConfig, list[str], Path, "list[DictConfig] | None"], Any]


def check_stage(
    cfg: DictConfig,
    config_name: str,
    choices: Mapping[str, Any],
    overrides: Sequence[str] = (),
    precheck: Precheck | None = None,
) -> None:
    """Every check a stage makes before it starts.

    ``stage`` equal to the primary config's name, :func:`tmaze.config.validate`, the checks
    that need Hydra's group ``choices`` (:func:`tmaze.config.validate_choices`), the paper
    stage's ``protocol.envs`` against the env configs on Hydra's search path, then
    ``precheck(cfg, overrides)`` (e.g. :func:`check_paper_cells`). A Hydra composition error
    raised by ``precheck`` becomes a :class:`ConfigError`. Needs an initialised Hydra (inside
    a stage, or :func:`compose_config`'s context) only for the search path and ``precheck``.
    """
    if cfg.get("stage") != config_name:
        raise ConfigError(
            "stage",
            f"got {cfg.get('stage')!r}",
            f"{config_name!r} (set by conf/{config_name}.yaml)",
        )
    validate(cfg)
    validate_choices(cfg, choices)
    if cfg.stage == "paper":
        options = _group_options("env")
        for i, name in enumerate(cfg.protocol.envs):
            if options and name not in options:
                raise ConfigError(
                    f"protocol.envs[{i}]", f"no env config {name!r}", ", ".join(options)
                )
    if precheck is not None:
        try:
            precheck(cfg, list(overrides))
        except ConfigError:
            raise
        except Exception as err:
            bad_input = as_config_error(err)
            if bad_input is None:
                raise
            raise bad_input from err


def check_sweep(config: DictConfig, jobs: Sequence[Sequence[str]]) -> list[str]:
    """Every check each job of a multirun would make before its work (:func:`check_hydra`,
    :func:`check_stage`, the paper stage's cells), in the launching process before any job
    is launched; one line per job that fails them (``job <n> (<overrides>): <error>``).

    Needs the running Hydra (its config loader composes each job as the launcher will);
    without one nothing is checked here and each job checks itself.
    """
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf, open_dict

    from tmaze.products import ProductError

    if not GlobalHydra.instance().is_initialized():
        return []
    loader = GlobalHydra.instance().config_loader()
    stage = str(config.hydra.job.config_name)
    hydra_args = OmegaConf.to_container(config.hydra.overrides.hydra, resolve=False) or []
    searchpath = [o for o in hydra_args if o.split("=")[0].lstrip("+~") == "hydra.searchpath"]
    problems = []
    width = min(len(j) for j in jobs) if jobs else 0
    varying = [i for i in range(width) if len({j[i] for j in jobs}) > 1]
    for num, overrides in enumerate(jobs):
        label = " ".join(overrides[i] for i in varying) or " ".join(overrides)
        try:
            job = loader.load_sweep_config(config, list(overrides))
            check_hydra(job.hydra, chdir_back=False)
            choices = dict(job.hydra.runtime.choices)
            with open_dict(job):
                del job["hydra"]
            precheck = check_paper_cells if stage == "paper" else None
            check_stage(job, stage, choices, [*searchpath, *overrides], precheck)
        except ProductError as err:
            problems.append(f"job {num} ({label}): input: {err}")
        except Exception as err:
            bad_input = as_config_error(err)
            if bad_input is None:
                raise
            problems.append(f"job {num} ({label}): {bad_input}")
    return problems


def check_paper_cells(cfg: DictConfig, overrides: list[str]) -> None:
    """The paper stage's checks of its cells, for callers outside a stage: compose and
    validate every cell (:func:`tmaze.stages.cell_configs`), then :func:`check_cells`."""
    from tmaze.stages import cell_configs

    check_cells(cell_configs(cfg, overrides))


def check_cells(cells: Sequence[DictConfig]) -> None:
    """Refuse two cells of one name (cells, their controllers and outputs are keyed by env
    name, sensors and noise)."""
    seen: set[tuple[str, int, float]] = set()
    for cell in cells:
        name = (str(cell.env.name), int(cell.robot.n_sensors), float(cell.evaluator.sensor_noise))
        if name in seen:
            raise ConfigError(
                "protocol.envs",
                f"two cells named env {name[0]}, {name[1]} sensors, noise {name[2]:g}",
                "env configs whose env.name is their file name",
            )
        seen.add(name)


def stage_main(
    config_name: str,
    objective: str,
    consumes: Mapping[str, Callable[..., Any]] | None = None,
    produces: str | None = None,
    covers: Covers | None = None,
    results: Sequence[str] = (),
    prestart: Prestart | None = None,
) -> Callable[[StageTask], Callable[[], Any]]:
    """Decorate a stage ``task(cfg, run, out) -> metric`` into a Hydra application.

    The wrapper validates ``cfg`` and opens the stage's run (:func:`tmaze.tracking.stage_run`)
    with the products it consumes already verified (``run.inputs``); ``task`` gets that run
    and the Hydra output directory. A reusable finished run returns its ``objective`` metric
    without calling ``task`` and copies ``results`` into the new output folder. The returned
    value is what a Hydra sweeper optimises.

    Parameters
    ----------
    config_name : str
        Primary config in ``conf/`` and the stage's name.
    objective : str
        Metric the stage returns (read back from a reused run).
    consumes : mapping, optional
        Product name -> loader ``(folder, expected_sha256, cfg, source) -> value``.
    produces : str, optional
        The product the stage writes.
    covers : callable, optional
        ``covers(cfg, overrides) -> cell configs`` for a stage that covers several cells.
    results : sequence of str
        Output files that hold the stage's result (copied from a reused run; printed).
    prestart : callable, optional
        ``prestart(cfg, overrides, out, cells)`` starts the stage's work once the config and
        its cells are checked, so that it runs while the MLflow run opens (seconds of
        imports and store access); the task gets it as ``started=``. Its ``cancel()`` is
        called when the run fails to open, when a finished run is reused, and on any error.
    """

    def decorate(task: StageTask) -> Callable[[], Any]:
        import hydra

        from tmaze import stages, tracking
        from tmaze.products import ProductError

        @functools.wraps(task)
        def checked(cfg: DictConfig) -> Any:
            from hydra.core.hydra_config import HydraConfig

            hydra_cfg = HydraConfig.get()
            out = output_dir()
            started = None
            _ENTERED[0] = True
            # SIGTERM unwinds like Ctrl-C: started workers are stopped, a run ends KILLED
            with contextlib.ExitStack() as stack, sigterm_raises():
                try:
                    check_hydra(hydra_cfg)
                    check_stage(cfg, config_name, dict(hydra_cfg.runtime.choices), task_overrides())
                    cells = None
                    if covers is not None:
                        try:
                            cells = covers(cfg, task_overrides())
                        except ConfigError:
                            raise
                        except Exception as err:  # a cell's composition error is bad input
                            bad_input = as_config_error(err)
                            if bad_input is None:
                                raise
                            raise bad_input from err
                        check_cells(cells)
                    if prestart is not None:
                        started = prestart(cfg, task_overrides(), out, cells)
                        stack.callback(started.cancel)
                    log.info("%s", _store_line(cfg))
                    run = stack.enter_context(
                        tracking.stage_run(
                            cfg,
                            config_name,
                            out,
                            consumes=consumes,
                            produces=produces,
                            covers=cells,
                            results=results,
                            description=stages.describe(config_name, cfg, cells),
                            objective=objective,
                        )
                    )
                except (ConfigError, ProductError, tracking.StoreError) as err:
                    if started is not None:
                        started.cancel()  # its outputs go before the folder does
                    _discard_output_dir()
                    kind = {ConfigError: "config", ProductError: "input"}.get(type(err), "tracking")
                    print(f"{kind} error: {err}", file=sys.stderr)
                    err.printed = True  # pickled with it from a sweep worker
                    if _in_multirun():
                        raise  # a failed job: Hydra runs the rest of the sweep, then reports it
                    sys.exit(2)
                except OSError as err:  # the machine, before the run opened (a full disk)
                    if started is not None:
                        started.cancel()
                    _discard_output_dir()
                    line = (
                        disk_full_line(err, "before the stage's run opened")
                        if is_disk_full(err)
                        else f"error: {type(err).__name__}: {err}; nothing was started"
                    )
                    print(line, file=sys.stderr)
                    err.printed = True
                    if _in_multirun():
                        raise
                    sys.exit(1)
                with console():
                    try:
                        if run.reused:
                            if started is not None:
                                started.cancel()
                            value = _reused_objective(run, objective)
                        elif prestart is not None:
                            value = task(cfg, run, out, started=started)
                        else:
                            value = task(cfg, run, out)
                    except FAULTS as err:  # the run (if any) has ended FAILED by now
                        _report_fault(err, out, run)
                        if _in_multirun():
                            raise
                        sys.exit(1)
                    except (ConfigError, ProductError) as err:
                        # bad input only the work could find (a world whose demonstrations
                        # fail although the probe passed): one line, the run ends FAILED
                        run_id = getattr(run, "run_id", None)
                        ended = f" (MLflow run {run_id} ended FAILED)" if run_id else ""
                        kind = "config" if isinstance(err, ConfigError) else "input"
                        print(f"{kind} error: {err}{ended}", file=sys.stderr)
                        err.printed = True
                        _discard_output_dir()
                        if _in_multirun():
                            raise
                        sys.exit(2)
            print(report(config_name, out, run, stages.result_text(config_name, out)), flush=True)
            return value

        app = hydra.main(config_path=str(CONF_DIR), config_name=config_name, version_base="1.3")(
            checked
        )

        @functools.wraps(task)
        def main() -> Any:
            _pin_blas_threads()
            register_configs()
            os.environ[LAUNCH_ENV] = launch_id()  # before Hydra resolves its folders
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                return app()  # the user asked for Hydra's full traces
            # Hydra re-raises instead of printing a composition error over several lines and
            # exiting 1; a bad input then gets one line and exit status 2 like a ConfigError.
            os.environ["HYDRA_FULL_ERROR"] = "1"
            _ENTERED[0] = False
            try:
                check_hydra_flags(sys.argv[1:])
                check_group_overrides(sys.argv[1:])
                check_interpolations(config_name, sys.argv[1:])
                return app()
            except OSError as err:
                from hydra.errors import HydraException

                if _ENTERED[0] or isinstance(err, HydraException):  # MissingConfigException
                    bad_input = as_config_error(err)
                    if bad_input is None:
                        raise
                    if not getattr(err, "printed", False):
                        print(f"config error: {bad_input}", file=sys.stderr)
                    sys.exit(2)
                # Hydra could not make or write the output folder: before any stage work
                code = _report_folder_error(err, multirun=_multirun_args(sys.argv[1:]))
                sys.exit(code)
            except KeyboardInterrupt:
                print(f"interrupted: {config_name} stopped by Ctrl-C", file=sys.stderr)
                sys.exit(128 + signal.SIGINT)
            except Terminated:
                print(f"terminated: {config_name} stopped by SIGTERM", file=sys.stderr)
                sys.exit(128 + signal.SIGTERM)
            except Exception as err:
                bad_input = as_config_error(err)
                if bad_input is None:
                    raise
                if not getattr(err, "printed", False):  # a sweep job printed its own
                    print(f"config error: {bad_input}", file=sys.stderr)
                if not _in_multirun():
                    _discard_output_dir()  # what Hydra made for the job, if anything
                sys.exit(2)
            finally:
                os.environ.pop("HYDRA_FULL_ERROR", None)

        # what Hydra runs with the composed config: tmaze.api runs it in-process (Hydra.run)
        main.hydra_task = checked  # type: ignore[attr-defined]
        return main

    return decorate
