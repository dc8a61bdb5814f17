# @package _global_
# experiment=best without DART.
defaults:
  - override /experiment: best
demonstrator:
  perturb_turn_deg: 0.0
