# @package _global_
# Each sensor a single ray.
robot:
  aperture_deg: 0.0
  rays_per_sensor: 1
