# @package _global_
# The expert turns by its true pose (not by what its sensors read).
demonstrator:
  turn_cue: pose
