"""The sweeper's config node, stored as ``hydra/sweeper: optuna``."""

from dataclasses import dataclass
from typing import Any

from hydra.core.config_store import ConfigStore


@dataclass
class TmazeOptunaSweeperConf:
    """``hydra.sweeper`` of ``hydra/sweeper=optuna``.

    ``params`` maps config keys to Hydra sweep syntax (``interval(a,b)``,
    ``tag(log, interval(a,b))``, ``int(interval(a,b))``, ``choice(...)``, ``range(...)``);
    sweep overrides on the command line join it. ``n_trials`` is the number of finished
    trials the study should hold (a rerun tops it up); ``n_jobs`` trials go to the launcher
    at once. ``seed`` null: the run's ``seed``. ``storage`` null: ``optuna.db`` beside the
    SQLite MLflow store. ``study_name`` null: ``<study>-<search config>``.
    """

    _target_: str = "hydra_plugins.tmaze_optuna_sweeper.optuna_sweeper.TmazeOptunaSweeper"
    params: Any = None
    sampler: str = "tpe"  # tpe | random | cmaes (with the cmaes package) | grid
    pruner: str = "none"  # none | median | successive_halving (on the paper stage's cells)
    pruner_startup_trials: Any = 5  # median: trials completed before any is pruned
    seed: Any = None
    n_trials: Any = 20
    n_jobs: Any = 1
    direction: str = "maximize"
    storage: Any = None
    study_name: Any = None
    allow_test: bool = False  # let trials test on protocol.split=test (tagged on the parent)


ConfigStore.instance().store(
    group="hydra/sweeper", name="optuna", node=TmazeOptunaSweeperConf, provider="tmaze"
)
