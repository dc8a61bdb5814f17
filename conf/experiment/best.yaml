# @package _global_
# Best controller found (docs/experiments.md): the test protocol and the world are untouched
# (geometry, the light sign lit with the drive, horizons, test sensor noise 0.01 / 0.05,
# actuator noise, robot sensors and limits, 10 reservoirs x 30 runs, 500 units); only how the
# controller is trained changes.
# Chosen on validation episodes (protocol.split=validation) of calibration seeds 1000 and 1001
# from a grid of 36 (python -m pipelines.paper -m sweep=calibrate_best, scored by
# python -m experiments.calibrate report --parent calibrate_best; experiments/calibration.json
# "best"): DART turn 10 / 15 / 20 deg x leak rate 0.2 / 0.3 / 0.5 x 200 / 400 demos x ridge
# 1e-5 / 1e-4, on the driving world. The winner meets every target on validation episodes
# (every entry >= the paper's, 7-sensor entries >= 0.95 / 0.90, no robot leaves the arm it
# reached) with the highest mean of 16 (0.986; DART 15 deg: 0.986 too, by 0.0002 less).
# A search of the same levers (search=best, docs/search.md § Re-finding experiment=best): its first
# study, `tmaze-best`, ran on seed 0's validation episodes by a config-precedence bug (fixed;
# the study is now `tmaze-best-seed1000`, not yet run), so its trial 9 (DART 17.35 deg,
# lr 0.406, 400 demos, ridge 2.31e-5; 0.9858 there against this file's 0.9817, and 0.9875
# against 0.9867 on seed 1001) cannot replace these values, which stay the grid's.
#   python -m pipelines.paper experiment=best
experiment: best
defaults:
  - override /model: leaky_esn
demonstrator:
  # DART noise-injected demonstrations: the executed turn gets an extra N(0, 20 deg), clipped
  # with the command to the robot's +-15 deg, while the label stays the expert's intended
  # command, so the data shows how to recover from drift. Validation mean of 16 with lr 0.2,
  # 400 demos: 10 / 15 / 20 deg -> 0.964 / 0.986 / 0.986.
  perturb_turn_deg: 20.0
  # Perturbed runs fool a sensed turn cue (the front sensor of a robot turned towards a side
  # wall reads that wall "ahead"): the expert labels by its true pose instead.
  turn_cue: pose
  goal_cue: pose
  only_correct: false      # a perturbed run that misses the goal still carries the right labels
  # 400 balanced demonstrations instead of 50: with DART 20 and lr 0.2, 200 -> 400 demos
  # takes the validation mean of 16 from 0.973 to 0.986.
  n_demos: 400
  perturb_speed: 0.0
  # The expert is shown standing at its goal until the horizon (the paper's demonstrations
  # end there, so its controllers drive on into the arm's end wall): a run's outcome no
  # longer depends on how long the test goes on after arrival.
  end_at_goal: false
model:
  nodes:
    reservoir:
      # leaky units (time constant ~5 steps) carry the sign seen while driving across the
      # 15-step gap of env B; with DART 20 and 400 demos, lr 0.2 / 0.3 / 0.5 -> 0.986 /
      # 0.983 / 0.979 (B 3 sensors 0.97 / 0.96 / 0.94).
      lr: 0.2
    readout:
      # ridge 1e-5 (1e-4: 0.982 with DART 20, lr 0.2, 400 demos)
      ridge: 1.0e-5
