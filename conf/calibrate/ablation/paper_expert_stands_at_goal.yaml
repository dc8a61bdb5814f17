# @package _global_
# The paper's settings + the expert shown standing at its goal to the horizon.
defaults:
  - override /experiment: paper
demonstrator:
  end_at_goal: false
