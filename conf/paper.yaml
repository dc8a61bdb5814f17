# Stage `paper`: the full protocol of Tables I and II (8 cells).
#   python -m pipelines.paper experiment=best
defaults:
  - config_schema
  - env: A
  - robot: sensors7
  - demonstrator: default
  - trainer: default
  - evaluator: default
  - protocol: paper
  - model: esn
  - tracking: default
  - experiment: null
  - sweep: null
  - debug: null
  - override hydra/job_logging: tmaze
  - override hydra/callbacks: mlflow
  - override hydra/help: tmaze
  - _self_

stage: paper
seed: 0                    # the one seed every random stream is derived from
study: tmaze               # MLflow experiment name
force: false               # recompute even if a finished run with the same config exists

hydra:
  help:
    header: |-
      tmaze paper: the paper's Tables I and II -- every (env, sensors, test noise) cell of
      protocol.*, each protocol.reservoirs controllers x protocol.runs_per_reservoir runs, one
      nested MLflow run per cell; prints both tables.
  run:
    dir: outputs/${stage}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${stage}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
