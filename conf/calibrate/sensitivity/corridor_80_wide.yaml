# @package _global_
# The corridor 80 d.u. wide, the start in its middle.
env:
  corridor_right_x: 380.0
  start_x: 340.0
