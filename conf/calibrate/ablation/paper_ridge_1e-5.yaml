# @package _global_
# The paper's settings + ridge 1e-5.
defaults:
  - override /experiment: paper
model:
  nodes:
    readout:
      ridge: 1.0e-5
