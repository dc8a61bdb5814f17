# @package _global_
# The sign at 50-100 d.u. (before calibration): conf/calibrate/sign/sign_50-100.yaml.
defaults:
  - /calibrate/sign: sign_50-100
