# @package _global_
# The expert turns and stops by its true pose.
demonstrator:
  turn_cue: pose
  goal_cue: pose
