"""Entry-point plumbing shared by the stage scripts in ``pipelines/``.

:func:`stage_main` wraps ``hydra.main``: it registers the config schemas, checks every value
before the stage does any work, and turns a :class:`~tmaze.config.ConfigError` into one line
on stderr, exit status 2 and no output directory left behind.
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
from collections.abc import Callable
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


def _discard_output_dir() -> None:
    try:
        path = output_dir()
    except ValueError:  # not running under Hydra
        return
    # Only what Hydra itself wrote is there yet; remove it so a bad config leaves nothing.
    if path.exists() and all(p.name in {".hydra"} or p.suffix == ".log" for p in path.iterdir()):
        shutil.rmtree(path)


def stage_main(config_name: str) -> Callable[[Callable[[DictConfig], Any]], Callable[[], Any]]:
    """Decorate a stage function ``f(cfg) -> metric`` into a Hydra application.

    Parameters
    ----------
    config_name : str
        Primary config in ``conf/`` (``demonstrate``, ``train``, ``evaluate``, ``paper``).
    """

    def decorate(task: Callable[[DictConfig], Any]) -> Callable[[], Any]:
        import hydra

        @functools.wraps(task)
        def checked(cfg: DictConfig) -> Any:
            try:
                validate(cfg)
            except ConfigError as err:
                _discard_output_dir()
                print(f"config error: {err}", file=sys.stderr)
                sys.exit(2)
            return task(cfg)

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
