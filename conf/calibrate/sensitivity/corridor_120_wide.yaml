# @package _global_
# The corridor 120 d.u. wide, the start in its middle.
env:
  corridor_right_x: 420.0
  start_x: 360.0
