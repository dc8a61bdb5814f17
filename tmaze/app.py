"""Entry-point plumbing shared by the stage scripts in ``pipelines/``.

:func:`stage_main` wraps ``hydra.main``: it registers the config schemas, checks every value
and every input before the stage does any work (a :class:`~tmaze.config.ConfigError`, an
unusable store or a bad upstream product becomes one line on stderr, exit status 2 and no
output directory left behind), opens the stage's MLflow run, short-cuts a stage whose
finished run can be reused, and ends by printing the result, the output folder, the run and
the command that opens it in the UI. :func:`compose_config` composes the same configs outside
a running stage (tests, notebooks, the gymnasium view).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from tmaze.config import ConfigError, register_configs, validate


def _conf_dir() -> Path:
    # An installed wheel ships the configs as tmaze/conf; a checkout keeps them top-level.
    packaged = Path(__file__).resolve().parent / "conf"
    return packaged if packaged.is_dir() else Path(__file__).resolve().parents[1] / "conf"


CONF_DIR = _conf_dir()
"""The primary config directory (``conf/`` of the checkout, or ``tmaze/conf`` installed)."""

log = logging.getLogger(__name__)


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

    if not HydraConfig.initialized():
        return []
    overrides = HydraConfig.get().overrides
    searchpath = [o for o in overrides.hydra if o.split("=")[0].lstrip("+~") == "hydra.searchpath"]
    return [*searchpath, *overrides.task]


def _in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def _discard_output_dir() -> None:
    try:
        path = output_dir()
    except ValueError:  # not running under Hydra
        return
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
        lines.append(f"store:      {store.display_uri}")
        lines.append(f"open:       {store.ui_command()}   ->  {store.run_url(run.run_id)}")
        lines.append(f"all runs:   {store.view_url()}")
    return "\n".join(lines)


def _store_line(cfg: DictConfig) -> str:
    from tmaze.tracking import redact_credentials

    if not cfg.tracking.enabled:
        return "MLflow store: none (tracking=off)"
    uri = str(cfg.tracking.uri)
    source = " (from MLFLOW_TRACKING_URI)" if os.environ.get("MLFLOW_TRACKING_URI") == uri else ""
    return f"MLflow store: {redact_credentials(uri)}{source}, experiment {cfg.tracking.experiment}"


def _one_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if "Available options" in str(err):  # a group choice that does not exist
        head = lines[0]
        options = [
            line for line in lines[2:] if not line.startswith(("Config search", "provider="))
        ]
        return f"{head}; allowed: {', '.join(options)}"
    cause = err.__cause__
    detail = str(cause).splitlines()[0] if cause is not None and str(cause) else ""
    return "; ".join([lines[0].rstrip("."), *([detail] if detail else [])])


def _refuse_bad_overrides(config_name: str) -> None:
    """Turn Hydra's multi-line composition errors (unknown key, wrong type, missing option)
    into one line and exit status 2, for a single run (a sweep composes per job)."""
    from hydra._internal.utils import get_args_parser
    from hydra.errors import (
        ConfigCompositionException,
        MissingConfigException,
        OverrideParseException,
    )

    args, _ = get_args_parser().parse_known_args()
    if args.help or args.hydra_help or args.cfg or args.info or args.multirun:
        return
    if args.shell_completion or args.config_path or args.config_name or args.config_dir:
        return  # Hydra's own modes and another config source: let Hydra compose
    try:
        compose_config(config_name, args.overrides)
    except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
        print(f"config error: {_one_line(err)}", file=sys.stderr)
        sys.exit(2)


StageTask = Callable[[DictConfig, Any, Path], float]
Covers = Callable[[DictConfig, list[str]], list[DictConfig]]


def stage_main(
    config_name: str,
    objective: str,
    consumes: Mapping[str, Callable[..., Any]] | None = None,
    produces: str | None = None,
    covers: Covers | None = None,
    results: Sequence[str] = (),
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
    """

    def decorate(task: StageTask) -> Callable[[], Any]:
        import hydra

        from tmaze import stages, tracking
        from tmaze.products import ProductError

        @functools.wraps(task)
        def checked(cfg: DictConfig) -> Any:
            log.info("%s", _store_line(cfg))
            out = output_dir()
            with contextlib.ExitStack() as stack:
                try:
                    validate(cfg)
                    cells = covers(cfg, task_overrides()) if covers is not None else None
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
                        )
                    )
                except (ConfigError, ProductError, tracking.StoreError) as err:
                    _discard_output_dir()
                    kind = {ConfigError: "config", ProductError: "input"}.get(type(err), "tracking")
                    print(f"{kind} error: {err}", file=sys.stderr)
                    if _in_multirun():
                        raise  # a failed job: Hydra runs the rest of the sweep, then reports it
                    sys.exit(2)
                with console():
                    value = run.metrics()[objective] if run.reused else task(cfg, run, out)
            print(report(config_name, out, run, stages.result_text(config_name, out)), flush=True)
            return value

        app = hydra.main(config_path=str(CONF_DIR), config_name=config_name, version_base="1.3")(
            checked
        )

        @functools.wraps(task)
        def main() -> Any:
            _pin_blas_threads()
            register_configs()
            _refuse_bad_overrides(config_name)
            return app()

        return main

    return decorate
