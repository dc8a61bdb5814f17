# @package _global_
# The colour a sensor reads when nothing is in range: red (0) instead of 1.
robot:
  empty_hue: 0.0
