# @package _global_
# The paper's settings + the leaky reservoir, lr 0.2.
defaults:
  - override /experiment: paper
  - override /model: leaky_esn
model:
  nodes:
    reservoir:
      lr: 0.2
