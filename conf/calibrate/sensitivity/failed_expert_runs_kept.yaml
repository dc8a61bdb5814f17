# @package _global_
# Demonstrations that miss the goal are kept.
demonstrator:
  only_correct: false
