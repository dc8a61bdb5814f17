# @package _global_
# Each sensor a 10-degree cone of 3 rays (the calibrated sensors, conf/robot/).
robot:
  aperture_deg: 10.0
  rays_per_sensor: 3
