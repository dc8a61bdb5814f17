# @package _global_
# The expert's calibration (docs/calibration.md §II): how it decides where to turn and stop x
# its turn distance x the goal depth, 400 demonstrations in env A and in B on calibration seed
# 1000 (3 x 2 x 3 x 3 x 2 = 108 jobs of the demonstrate stage), each rule's path length against
# the paper's (26.3 ± 1.6 steps in A, 34.9 ± 1.5 in B):
#   python -m pipelines.demonstrate -m sweep=calibrate_expert
#   python -m experiments.calibrate report --parent calibrate_expert
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      demonstrator.turn_cue: pose,opening,front
      demonstrator.goal_cue: pose,front
      demonstrator.turn_distance: 90.0,100.0,110.0
      env.goal_depth: 35.0,40.0,45.0
      demonstrator.n_demos: 400
      env: A,B
      seed: 1000
