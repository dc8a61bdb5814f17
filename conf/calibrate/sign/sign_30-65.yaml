# @package _global_
# The search's light sign from 30 to 65 d.u. along the corridor wall (docs/calibration.md §I.3).
env:
  sign_y_min: 30.0
  sign_y_max: 65.0
