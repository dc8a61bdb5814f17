# @package _global_
# Each sensor a 20-degree cone of 3 rays (the search's sensor models, docs/calibration.md §I.3).
robot:
  aperture_deg: 20.0
  rays_per_sensor: 3
