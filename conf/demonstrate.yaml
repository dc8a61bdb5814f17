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
  - limits: default
  - world: null            # world=standstill: the sign lit during the warm-up too (docs/calibration.md)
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

# One folder per launching process: the second plus the launcher's id (TMAZE_LAUNCH_ID, set
# by tmaze.app before Hydra composes and inherited by sweep workers), so two launches in the
# same second never share a folder. The stage's name comes from the primary config, never
# from a value the user can override.
hydra:
  help:
    header: |-
      tmaze demonstrate: drive the scripted expert through the T-maze and record an imitation
      dataset (demos/: demos.npz + checksummed manifest), its summary and two figures.
  run:
    dir: outputs/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
  sweep:
    dir: multirun/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
    subdir: ${hydra.job.num}
