# @package _global_
# Cue-to-turn delay beyond env B: corridor length x leak rate (env=long, 4 x 3 = 12 jobs):
#   python -m pipelines.evaluate -m sweep=delay hydra/launcher=joblib
# The basic sweeper takes a cartesian product, so the horizon cannot follow each scale; it is
# fixed at what the longest corridor needs at cruise speed, 38 + 146 * (5 - 1) / 17 ~ 72 steps
# (env A: 38, B: 46, long: 56 by the same rule), plus a margin.
defaults:
  - override /env: long

env:
  horizon: 76              # [steps]

# The fixed horizon leaves the short corridors 30 steps after the goal: a controller trained
# only up to the goal (demonstrator.end_at_goal, the paper's protocol) drives on, bounces off
# the arm's end wall and can leave the arm. Demonstrations to the full horizon, the expert
# standing at its goal, teach it to stop (on the paper's protocol this costs nothing:
# experiments/calibration.json "ablation", 0.972 -> 0.967 on validation episodes).
demonstrator:
  end_at_goal: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      env.corridor_scale: 2.5,3.0,4.0,5.0
      model.nodes.reservoir.lr: 0.2,0.5,1.0
