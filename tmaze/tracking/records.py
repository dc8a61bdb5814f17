"""What a run shows as columns of MLflow's runs table, and what goes into its one table.

A cell has ~90 config leaves and ~70 numbers; shown all, they flood the runs table (every
key of every run is a column). A run's record therefore splits in two:

- **columns**: the *headline* params (:func:`headline_params`: the keys that say what the
  cell is -- seed, env, sensors, noise, model graph, trainer, protocol -- and every key the
  run's overrides set) and the *headline* metrics (:func:`split_metrics`: success per side
  and overall with the overall interval, ``neither``, collision rates, the cue-to-turn gap,
  the paper's entries, the training NRMSE);
- **one table artifact**, :data:`DETAIL_TABLE` (an MLflow table of one row:
  ``mlflow.load_table("difficulty.json", run_ids=[...])`` gives one row per run): every
  other metric -- the per-side intervals, ``difficulty.*`` and ``demos.*`` -- under the same
  keys. The whole config stays in the run's ``config.yaml`` and its hash in
  ``tmaze.config_hash``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

DETAIL_TABLE = "difficulty.json"
"""The run artifact holding the metrics that are not columns (one row, one column a key)."""

HEADLINE_PARAMS = (
    "seed",
    "experiment",
    "debug",
    "env.name",
    "env.corridor_scale",
    "env.horizon",
    "robot.n_sensors",
    "evaluator.sensor_noise",
    "evaluator.engine",
    "model.name",
    "model.edges",
    "model.nodes",
    "demonstrator.n_demos",
    "trainer",
    "protocol",
    "hydra.overrides",
)
"""Config keys (and the leaves under them) a cell run shows as params."""

DETAIL_PREFIXES = ("difficulty.", "demos.")
"""Metric families that go into :data:`DETAIL_TABLE`..."""
HEADLINE_DETAIL = ("difficulty.collision_before_goal_rate",)
"""...but for these, which stay columns."""
DETAIL_METRICS = (
    "success_left_ci_low",
    "success_left_ci_high",
    "success_right_ci_low",
    "success_right_ci_high",
)
"""Further metrics that go into :data:`DETAIL_TABLE` (the overall interval stays a column)."""


def _under(key: str, roots: Sequence[str]) -> bool:
    return any(key == r or key.startswith(r + ".") for r in roots)


def headline_params(params: Mapping[str, str], overrides: Sequence[str] | None) -> dict[str, str]:
    """The params of ``params`` (flattened config leaves) a cell run logs.

    Parameters
    ----------
    params : mapping of str to str
        Every leaf, :func:`~tmaze.tracking.provenance.flatten_config` of the cell's config.
    overrides : sequence of str or None
        The job's Hydra overrides: every leaf under a key they set is kept too (a swept or
        overridden value is always a column).

    Returns
    -------
    dict of str to str
        The leaves under :data:`HEADLINE_PARAMS` and under the overridden keys, in
        ``params``' order (about 30 for the default graph).
    """
    from tmaze.tracking.names import named_overrides

    roots = [*HEADLINE_PARAMS, *(k for k, _ in named_overrides(overrides or []))]
    return {k: v for k, v in params.items() if _under(k, roots)}


def is_headline_metric(key: str) -> bool:
    """Whether metric ``key`` is a column of the runs table (else it goes to the table)."""
    if key in HEADLINE_DETAIL:
        return True
    return not (key.startswith(DETAIL_PREFIXES) or key in DETAIL_METRICS)


def split_metrics(metrics: Mapping[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """``(headline, detail)``: the metrics logged as metrics, and those for
    :data:`DETAIL_TABLE`, each in ``metrics``' order."""
    headline = {k: v for k, v in metrics.items() if is_headline_metric(k)}
    detail = {k: v for k, v in metrics.items() if not is_headline_metric(k)}
    return headline, detail


def detail_row(detail: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rows of :data:`DETAIL_TABLE`: one, keyed by metric ([] when there is nothing)."""
    return [dict(detail)] if detail else []
