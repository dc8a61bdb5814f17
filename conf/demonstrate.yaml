# Stage `demonstrate`: drive the scripted expert through the maze and record a dataset.
#   python -m pipelines.demonstrate env=A robot=sensors7 seed=0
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

stage: demonstrate
seed: 0                    # the one seed every random stream is derived from
study: tmaze               # MLflow experiment name
force: false               # recompute even if a finished run with the same config exists

hydra:
  help:
    header: |-
      tmaze demonstrate: drive the scripted expert through the T-maze and record an imitation
      dataset (demos/: demos.npz + checksummed manifest), its summary and two figures.
  run:
    dir: outputs/${stage}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${stage}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
