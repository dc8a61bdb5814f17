# @package _global_
# experiment=best re-found by a search (docs/search.md § Re-finding experiment=best): the
# levers experiments/calibrate.py's `best` grid searched (DART turn noise, leak rate, number of
# demonstrations, ridge; 36 points of 10-20 deg x 0.2-0.5 x 200/400 x 1e-5-1e-4), as a TPE
# search over a box that holds that grid, on validation episodes of the calibration seed 1000
# (tmaze.protocol.CALIBRATION_SEEDS; never the reported seeds 0, 1, 2):
#   python -m pipelines.paper -m search=best hydra/launcher=joblib hydra.launcher.n_jobs=2
# Every other setting is experiment=best's. Its grid's winner scores 0.9854 on these episodes
# (the mean of 16 on seed 1000; 0.9860 over seeds 1000 and 1001).
defaults:
  - override /experiment: best
  - override /hydra/sweeper: optuna

hydra:
  mode: MULTIRUN
  sweeper:
    # The study of seed 1000. A top-level `seed: 1000` here lost to the stage config's own
    # `seed: 0` (conf/paper.yaml lists _self_ last), so study `tmaze-best` ran on seed 0's
    # validation episodes (docs/search.md, correction): the seed is a fixed value of every
    # trial now, and the study has a new name so the two never mix.
    study_name: tmaze-best-seed1000
    seed: 1000               # the sampler's
    sampler: tpe
    pruner: none
    n_trials: 60
    n_jobs: 2
    params:
      seed: choice(1000)     # every trial's (a one-value choice; seed=choice(1001) replaces it)
      demonstrator.perturb_turn_deg: interval(5.0, 25.0)
      model.nodes.reservoir.lr: interval(0.1, 0.6)
      demonstrator.n_demos: choice(200, 400)
      model.nodes.readout.ridge: tag(log, interval(1.0e-6, 1.0e-4))

protocol:
  split: validation
