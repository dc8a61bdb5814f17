# @package _global_
# The sensor model of conf/calibrate/sensors/single_ray.yaml.
defaults:
  - /calibrate/sensors: single_ray
