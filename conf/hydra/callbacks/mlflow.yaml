# One MLflow parent run per multirun (-m); every job's stage run nests under it, and the parent
# ends with its results (sweep_summary.csv/.md beside multirun.yaml, the best jobs, figures,
# a saved view with charts), FAILED if any job failed (see docs/tracking.md).
# Stage configs enable it with `- override hydra/callbacks: mlflow` in their defaults list.
mlflow:
  _target_: tmaze.tracking.MLflowSweepCallback
  blas_threads: 1          # BLAS/OpenMP threads per launcher worker (null: leave alone)
