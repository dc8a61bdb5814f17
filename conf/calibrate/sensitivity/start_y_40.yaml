# @package _global_
# The start 40 d.u. up the corridor (before calibration).
env:
  start_y: 40.0
