# @package _global_
# The paper's settings + the pose-cued expert alone (no DART; its failed runs kept).
defaults:
  - override /experiment: paper
demonstrator:
  turn_cue: pose
  goal_cue: pose
  only_correct: false
