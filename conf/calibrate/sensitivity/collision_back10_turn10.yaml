# @package _global_
# The collision rule of conf/calibrate/collision/back10_turn10.yaml.
defaults:
  - /calibrate/collision: back10_turn10
