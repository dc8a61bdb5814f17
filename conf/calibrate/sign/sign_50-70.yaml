# @package _global_
# The search's light sign from 50 to 70 d.u. along the corridor wall (docs/calibration.md §I.3).
env:
  sign_y_min: 50.0
  sign_y_max: 70.0
