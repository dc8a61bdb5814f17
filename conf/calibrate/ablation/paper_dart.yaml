# @package _global_
# The paper's settings + DART 20 deg on the pose-cued expert (its failed runs kept).
defaults:
  - override /experiment: paper
demonstrator:
  perturb_turn_deg: 20.0
  turn_cue: pose
  goal_cue: pose
  only_correct: false
