# @package _global_
# Delay study row adaptive_esn (docs/delay.md, docs/adaptive.md): the paper's proposal, the
# leak rate adapting online between lr_min (slowly varying input: long memory) and lr_max 1.0
# (abrupt change), chosen per corridor on validation episodes over the slow end lr_min and
# how large a change must be to speed the reservoir up (sensitivity x the usual change):
#   python -m pipelines.paper -m sweep=delay_study_adaptive      # 6 lengths x 4 = 24 jobs
# sensitivity 4, the grid's edge, won from 2x on: the running scale follows the sensor noise,
# so while driving z ~ 1/sensitivity and lr ~ lr_min + (lr_max - lr_min) / (1 + sensitivity),
# not lr_min (docs/delay.md); the study extends the grid (24 jobs more):
#   python -m pipelines.paper -m sweep=delay_study_adaptive \
#       model.nodes.reservoir.lr_min=0.01,0.02 model.nodes.reservoir.sensitivity=16.0,64.0
#   python -m experiments.delay_study choose --parent delay_study_adaptive
defaults:
  - delay_study
  - override /model: adaptive_esn

model:
  nodes:
    readout:
      ridge: 1.0e-5        # as the leak row: leaky states, the same training

hydra:
  sweeper:
    params:
      model.nodes.reservoir.lr_min: 0.02,0.05
      model.nodes.reservoir.sensitivity: 1.0,4.0
