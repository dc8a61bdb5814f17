# @package _global_
# experiment=best trained on demonstrations that end at the goal (never shown a stop).
defaults:
  - override /experiment: best
demonstrator:
  end_at_goal: true
