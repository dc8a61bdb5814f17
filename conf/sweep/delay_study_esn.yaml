# @package _global_
# Delay study row "the paper's ESN" (docs/delay.md): model=esn as published (500 units,
# sr 0.9, lr 1.0, input scaling 0.1, ridge 1e-6). Nothing to choose, so no validation sweep;
# on test episodes, the full protocol (6 jobs):
#   python -m pipelines.paper -m sweep=delay_study_esn protocol.split=test seed=0 \
#       protocol.reservoirs=10 protocol.runs_per_reservoir=30
defaults:
  - delay_study
  - override /model: esn
