# @package _global_
# experiment=best.
defaults:
  - override /experiment: best
