# @package _global_
# The sensor model of conf/calibrate/sensors/cone_20deg.yaml.
defaults:
  - /calibrate/sensors: cone_20deg
