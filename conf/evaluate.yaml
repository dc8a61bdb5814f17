# Stage `evaluate`: closed-loop test of a train run's controller.
defaults:
  - config_schema
  - env: A
  - robot: sensors7
  - demonstrator: default
  - trainer: default
  - evaluator: default
  - protocol: paper
  - model: esn
  - tracking: sqlite
  - experiment: null
  - sweep: null
  - debug: null
  - override hydra/job_logging: tmaze
  - override hydra/callbacks: mlflow
  - _self_

stage: evaluate
seed: 0                    # the one seed every random stream is derived from
study: tmaze               # MLflow experiment name
force: false               # recompute even if a finished run with the same config exists

hydra:
  run:
    dir: outputs/${stage}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${stage}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
inputs:
  demos: null              # demos/ folder (or the demos.npz in it) or demonstrate run id; null = latest matching run
  controllers: null        # controllers/ folder or train run id; null = latest matching run
