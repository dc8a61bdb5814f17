"""Entry-point plumbing shared by the stage scripts in ``pipelines/``.

:func:`stage_main` wraps ``hydra.main``: it registers the config schemas, checks every value
before the stage does any work (a :class:`~tmaze.config.ConfigError` becomes one line on
stderr, exit status 2 and no output directory left behind), opens the stage's MLflow run and
short-cuts a stage whose finished run can be reused. :func:`compose_config` composes the same
configs outside a running stage (tests, notebooks, the gymnasium view).
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from tmaze.config import ConfigError, register_configs, validate

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def _pin_blas_threads() -> None:
    # Several jobs (joblib workers, cells) share two cores: one BLAS thread each is fastest.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def output_dir() -> Path:
    """The Hydra run (or sweep job) directory of the running stage."""
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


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


StageTask = Callable[[DictConfig, Any, Path], float]


def stage_main(config_name: str, objective: str) -> Callable[[StageTask], Callable[[], Any]]:
    """Decorate a stage ``task(cfg, run, out) -> metric`` into a Hydra application.

    The wrapper validates ``cfg``, configures MLflow from ``cfg.tracking`` and opens the
    stage's run (:func:`tmaze.tracking.stage_run`); ``task`` gets that run and the Hydra output
    directory. A reusable finished run returns its ``objective`` metric without calling
    ``task``. The returned value is what a Hydra sweeper optimises.

    Parameters
    ----------
    config_name : str
        Primary config in ``conf/`` and the stage's name.
    objective : str
        Metric the stage returns (read back from a reused run).
    """

    def decorate(task: StageTask) -> Callable[[], Any]:
        import hydra

        @functools.wraps(task)
        def checked(cfg: DictConfig) -> Any:
            try:
                validate(cfg)
            except ConfigError as err:
                _discard_output_dir()
                print(f"config error: {err}", file=sys.stderr)
                if _in_multirun():
                    raise  # a failed job: Hydra runs the rest of the sweep, then reports it
                sys.exit(2)
            from tmaze import tracking

            out = output_dir()
            tracking.configure(cfg.tracking)
            with tracking.stage_run(cfg, config_name, out) as run:
                if run.reused:
                    return run.metrics()[objective]
                return task(cfg, run, out)

        app = hydra.main(config_path=str(CONF_DIR), config_name=config_name, version_base="1.3")(
            checked
        )

        @functools.wraps(task)
        def main() -> Any:
            _pin_blas_threads()
            register_configs()
            return app()

        return main

    return decorate
