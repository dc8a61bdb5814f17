# @package _global_
# The collision rule of conf/calibrate/collision/back3_turn5.yaml.
defaults:
  - /calibrate/collision: back3_turn5
