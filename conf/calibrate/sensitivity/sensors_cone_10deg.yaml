# @package _global_
# The sensor model of conf/calibrate/sensors/cone_10deg.yaml.
defaults:
  - /calibrate/sensors: cone_10deg
