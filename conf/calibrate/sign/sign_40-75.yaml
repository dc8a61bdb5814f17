# @package _global_
# The search's light sign from 40 to 75 d.u. along the corridor wall (docs/calibration.md §I.3).
env:
  sign_y_min: 40.0
  sign_y_max: 75.0
