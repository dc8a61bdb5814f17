# @package _global_
# A robot of radius 15 d.u., its start 25 d.u. up the corridor.
robot:
  radius: 15.0
env:
  start_y: 25.0
