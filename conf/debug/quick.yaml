# @package _global_
# A protocol small enough for a smoke run (seconds).
protocol:
  reservoirs: 2
  runs_per_reservoir: 4
demonstrator:
  n_demos: 6
