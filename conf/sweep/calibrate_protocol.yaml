# @package _global_
# experiment=paper and experiment=best on test episodes of three calibration seeds (the
# reported seeds 0, 1, 2 are run one by one with python -m pipelines.paper; 6 jobs):
#   python -m pipelines.paper -m sweep=calibrate_protocol
#   python -m experiments.calibrate report --parent calibrate_protocol
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      experiment: paper,best
      seed: 1000,1001,1002
