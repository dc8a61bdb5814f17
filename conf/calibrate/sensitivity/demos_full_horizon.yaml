# @package _global_
# Demonstrations run the full horizon, the expert standing at its goal.
demonstrator:
  end_at_goal: false
