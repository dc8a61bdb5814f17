# @package _global_
# A collision steps back 10 d.u. and turns 10 degrees away from the wall.
robot:
  collision_step_back: 10.0
  collision_turn_deg: 10.0
