# @package _global_
# Reservoir size x spectral radius x leak rate (27 jobs) in the default cell (env A, 7 sensors):
#   python -m pipelines.evaluate -m sweep=reservoir hydra/launcher=joblib
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.nodes.reservoir.units: 100,300,500
      model.nodes.reservoir.sr: 0.5,0.9,1.2
      model.nodes.reservoir.lr: 0.1,0.5,1.0
