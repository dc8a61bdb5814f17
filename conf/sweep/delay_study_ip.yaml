# @package _global_
# Delay study row IPReservoir (model=ip_esn, docs/delay.md): intrinsic plasticity fitted on
# the demonstrations in the train stage, then the readout. IP adapts each unit's gain and
# bias, not its time constant, so the leak is its hyperparameter here: the shipped lr 1.0
# and a leaky 0.2 (the fixed-leak row's value at env B), chosen per corridor on validation:
#   python -m pipelines.paper -m sweep=delay_study_ip            # 6 lengths x 2 = 12 jobs
# lr 0.2, the grid's edge, won on every corridor, so the study adds lr 0.05 (6 jobs more):
#   python -m pipelines.paper -m sweep=delay_study_ip model.nodes.reservoir.lr=0.05
#   python -m experiments.delay_study choose --parent delay_study_ip
defaults:
  - delay_study
  - override /model: ip_esn

model:
  nodes:
    readout:
      ridge: 1.0e-5        # as the leak row

hydra:
  sweeper:
    params:
      model.nodes.reservoir.lr: 0.2,1.0
