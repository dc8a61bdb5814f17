# @package _global_
# A collision steps back 3 d.u. and turns 5 degrees away from the wall (the calibrated rule).
robot:
  collision_step_back: 3.0
  collision_turn_deg: 5.0
