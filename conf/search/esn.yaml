# @package _global_
# An Optuna search over the echo state network's reservoir and readout (docs/search.md):
#   python -m pipelines.paper -m search=esn                       # 20 trials, TPE, seed ${seed}
#   python -m pipelines.paper -m search=esn hydra.sweeper.n_trials=50 hydra/launcher=joblib \
#       hydra.sweeper.n_jobs=2 hydra.launcher.n_jobs=2            # 2 trials at a time
# Each trial is one paper run (its return value, success_mean, is maximised) on validation
# episodes: a search never chooses on the test episodes the tables report. The study lives in
# optuna.db beside the MLflow store; the same command again resumes it (n_trials counts the
# finished trials of the study).
defaults:
  - override /hydra/sweeper: optuna

hydra:
  mode: MULTIRUN
  sweeper:
    sampler: tpe
    pruner: none
    n_trials: 20
    params:
      model.nodes.reservoir.sr: interval(0.5, 1.5)
      model.nodes.reservoir.lr: interval(0.05, 1.0)
      model.nodes.reservoir.input_scaling: tag(log, interval(0.01, 1.0))
      model.nodes.readout.ridge: tag(log, interval(1.0e-9, 1.0e-2))

protocol:
  split: validation
