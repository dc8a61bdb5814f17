# One MLflow parent run per multirun (-m); every job's stage run nests under it, and the parent
# ends with a summary table + plot, FAILED if any job failed (see docs/tracking.md).
# Stage configs enable it with `- override hydra/callbacks: mlflow` in their defaults list.
mlflow:
  _target_: tmaze.tracking.MLflowSweepCallback
  blas_threads: 1          # BLAS/OpenMP threads per launcher worker (null: leave alone)
  summary_metrics: null    # metrics to plot; null: *success*, else left/right/overall/neither
