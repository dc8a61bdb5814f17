# @package _global_
# experiment=best with 50 demonstrations.
defaults:
  - override /experiment: best
demonstrator:
  n_demos: 50
