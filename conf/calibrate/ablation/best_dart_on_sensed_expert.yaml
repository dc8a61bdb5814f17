# @package _global_
# experiment=best with DART on the sensor-cued expert.
defaults:
  - override /experiment: best
demonstrator:
  turn_cue: front
  goal_cue: front
