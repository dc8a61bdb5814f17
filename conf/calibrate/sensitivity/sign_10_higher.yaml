# @package _global_
# The sign 10 d.u. further from the start: 50-70.
env:
  sign_y_min: 50.0
  sign_y_max: 70.0
