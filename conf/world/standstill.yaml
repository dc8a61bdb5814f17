# @package _global_
# The stand-still world: issue 8's calibration, before the cue was moved into the drive
# (docs/calibration.md). The light sign is lit from the first stand-still observation, so the
# 7-sensor robot sees it during the whole 20-step warm-up in about two thirds of the episodes;
# sign, sensors and collision rule as that calibration chose them.
#   python -m pipelines.paper world=standstill
env:
  sign_lit_from: start
  sign_y_min: 30.0         # [d.u.]
  sign_y_max: 50.0         # [d.u.]
robot:
  collision_step_back: 10.0  # [d.u.]
  collision_turn_deg: 10.0   # [deg]
