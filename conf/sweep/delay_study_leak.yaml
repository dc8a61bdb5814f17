# @package _global_
# Delay study row "the best fixed leak" (docs/delay.md): the paper's ESN with leaky units
# (model=leaky_esn), its leak rate chosen per corridor on validation episodes -- time
# constants ~1/lr = 2.5 to 20 steps against gaps of 6 to ~80 steps:
#   python -m pipelines.paper -m sweep=delay_study_leak          # 6 lengths x 4 = 24 jobs
# lr 0.05, the grid's edge, won from 5x on, so the study extends it (12 jobs more):
#   python -m pipelines.paper -m sweep=delay_study_leak model.nodes.reservoir.lr=0.01,0.02
#   python -m experiments.delay_study choose --parent delay_study_leak   # the test commands
defaults:
  - delay_study
  - override /model: leaky_esn

model:
  nodes:
    readout:
      ridge: 1.0e-5        # experiment=best's (leaky states, the same training)

hydra:
  sweeper:
    params:
      model.nodes.reservoir.lr: 0.05,0.1,0.2,0.4
