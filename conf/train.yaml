# Stage `train`: fit the readout of a controller on a demonstrate run's dataset.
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

stage: train
seed: 0                    # the one seed every random stream is derived from
study: tmaze               # MLflow experiment name
force: false               # recompute even if a finished run with the same config exists

hydra:
  help:
    header: |-
      tmaze train: fit the readouts of the protocol.reservoirs controllers of one (env, sensors)
      pair on demonstrations (inputs.demos, or the latest matching demonstrate run) and log
      each controller as an MLflow model.
  run:
    dir: outputs/${stage}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${stage}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
inputs:
  demos: null              # demos/ folder (or the demos.npz in it) or demonstrate run id; null = latest matching run
  controllers: null        # controllers/ folder or train run id; null = latest matching run
