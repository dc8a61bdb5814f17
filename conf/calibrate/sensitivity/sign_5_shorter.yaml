# @package _global_
# The sign 5 d.u. shorter: 40-55.
env:
  sign_y_max: 55.0
