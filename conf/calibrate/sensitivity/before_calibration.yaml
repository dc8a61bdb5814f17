# @package _global_
# The world before calibration: start 40, sign 50-100, corridor 150, goal depth 35,
# the pose-cued expert running the full horizon, its failed runs kept.
env:
  start_y: 40.0
  sign_y_min: 50.0
  sign_y_max: 100.0
  corridor_length: 150.0
  goal_depth: 35.0
demonstrator:
  turn_cue: pose
  goal_cue: pose
  end_at_goal: false
  only_correct: false
