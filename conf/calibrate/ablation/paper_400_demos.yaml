# @package _global_
# The paper's settings + 400 demonstrations.
defaults:
  - override /experiment: paper
demonstrator:
  n_demos: 400
