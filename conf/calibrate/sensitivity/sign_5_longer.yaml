# @package _global_
# The sign 5 d.u. longer: 40-65 (the calibrated sign is 40-60).
env:
  sign_y_max: 65.0
