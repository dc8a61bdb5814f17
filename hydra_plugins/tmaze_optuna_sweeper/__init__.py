"""tmaze's Hydra sweeper for Optuna >= 4: ``hydra/sweeper=optuna`` (see docs/search.md).

The maintained ``hydra-optuna-sweeper`` pins ``optuna<3``; this plugin is the project's own.
Hydra finds it by scanning the ``hydra_plugins`` namespace package; the work is done by
:mod:`tmaze.search`. Importing this package imports neither Optuna nor MLflow (Hydra scans
plugins at every start).
"""
