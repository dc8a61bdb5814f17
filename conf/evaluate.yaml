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
  - tracking: default
  - limits: default
  - cache: default
  - world: null            # world=standstill: the sign lit during the warm-up too (docs/calibration.md)
  - experiment: null
  - sweep: null
  - debug: null
  - override hydra/job_logging: tmaze
  - override hydra/callbacks: mlflow
  - override hydra/help: tmaze
  - _self_

stage: evaluate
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
      tmaze evaluate: one table cell (env x sensors x test noise): closed-loop test of a train
      run's controllers (inputs.controllers, or the latest matching train run; else it trains
      them), success per goal side with 95 % intervals.
  run:
    dir: outputs/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
  sweep:
    dir: multirun/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
    subdir: ${hydra.job.num}
inputs:
  demos: null              # demos/ folder (or the demos.npz in it) or demonstrate run id; null = latest matching run
  controllers: null        # controllers/ folder or train run id; null = latest matching run
