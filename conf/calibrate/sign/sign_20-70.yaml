# @package _global_
# The search's light sign from 20 to 70 d.u. along the corridor wall (docs/calibration.md §I.3).
env:
  sign_y_min: 20.0
  sign_y_max: 70.0
