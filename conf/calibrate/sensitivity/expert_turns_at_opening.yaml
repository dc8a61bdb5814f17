# @package _global_
# The expert turns when the goal side opens.
demonstrator:
  turn_cue: opening
