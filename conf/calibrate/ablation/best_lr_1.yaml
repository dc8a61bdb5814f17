# @package _global_
# experiment=best with the paper's lr 1.0.
defaults:
  - override /experiment: best
model:
  nodes:
    reservoir:
      lr: 1.0
