# @package _global_
# experiment=paper: the paper's settings.
defaults:
  - override /experiment: paper
