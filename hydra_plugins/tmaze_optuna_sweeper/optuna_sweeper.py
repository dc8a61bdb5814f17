"""The Sweeper plugin: Hydra's interface around :func:`tmaze.search.run_search`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig


class TmazeOptunaSweeper(Sweeper):
    """An Optuna study whose trials are the multirun's jobs (``hydra/sweeper=optuna``).

    Settings are read from ``config.hydra.sweeper`` (:class:`.config.TmazeOptunaSweeperConf`)
    when the search runs, so the keyword arguments Hydra passes are only kept for reference.
    """

    def __init__(self, **settings: Any) -> None:
        self.settings = settings
        self.config: DictConfig | None = None
        self.launcher: Any = None
        self.hydra_context: HydraContext | None = None

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        from hydra.core.plugins import Plugins

        self.hydra_context = hydra_context
        self.config = config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    def sweep(self, arguments: Sequence[str]) -> Any:
        from tmaze.search import run_search

        assert self.config is not None and self.launcher is not None
        return run_search(self.config, self.launcher, list(arguments))
