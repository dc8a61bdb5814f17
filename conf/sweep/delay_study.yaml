# @package _global_
# The delay study (issue 21 item 4, docs/delay.md): what every row's sweep shares -- the world
# where the sign is received while driving (env=long: A's corridor stretched by
# env.corridor_scale, horizon following it, conf/env/long.yaml), 7 sensors, both test noises
# (1 %, 5 %: the paper stage's two cells of one (env, sensors) pair), the full protocol
# (10 reservoirs x 30 runs per cell), one training for every row.
# Not run alone: each row's sweep (delay_study_{esn,leak,adaptive,ip}.yaml) includes it.
defaults:
  - override /env: long
  - override /robot: sensors7

# Validation episodes of a calibration seed (tmaze.protocol.CALIBRATION_SEEDS) choose each
# row's hyperparameters; the chosen ones run again with protocol.split=test seed=0 (the
# commands: python -m experiments.delay_study choose ...). The seed is a swept value (a config
# value would lose to the primary config's seed: 0), so seed=0 on the command line wins.
# Validation is half the reported protocol's training (5 reservoirs; 40 runs each, 200 per
# cell, 400 per candidate over both noises) so that every row's candidates fit the compute;
# the test runs are the full protocol (protocol.reservoirs=10 protocol.runs_per_reservoir=30).
protocol:
  envs: [long]             # the paper stage's cells: this pair's two noises, not the paper's grid
  sensors: [7]
  split: validation
  reservoirs: 5
  runs_per_reservoir: 40
  workers: 1               # one pair per job; the machine's other core is not ours

# experiment=best's training (docs/experiments.md), the same for every row so that the rows
# differ in the reservoir only: DART 20 deg on the pose-cued expert, 400 demonstrations, and
# the expert shown standing at its goal to the horizon (a run's outcome does not depend on
# how long the test goes on after arrival; conf/sweep/delay.yaml).
demonstrator:
  perturb_turn_deg: 20.0
  perturb_speed: 0.0
  turn_cue: pose
  goal_cue: pose
  only_correct: false
  n_demos: 400
  end_at_goal: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      env.corridor_scale: 1.0,2.0,3.0,5.0,7.0,10.0
      seed: 1000
