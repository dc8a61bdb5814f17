# @package _global_
# How experiment=best was chosen (docs/experiments.md): its levers as a grid on top of
# experiment=best -- DART turn noise x leak rate x demonstrations x ridge (36 worlds) -- on
# validation episodes of calibration seeds 1000, 1001 (72 jobs):
#   python -m pipelines.paper -m sweep=calibrate_best
#   python -m experiments.calibrate report --parent calibrate_best
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      experiment: best
      protocol.split: validation
      demonstrator.perturb_turn_deg: 10.0,15.0,20.0
      model.nodes.reservoir.lr: 0.2,0.3,0.5
      demonstrator.n_demos: 200,400
      model.nodes.readout.ridge: 1e-05,0.0001
      seed: 1000,1001
