# @package _global_
# Cue-to-turn delay beyond env B: corridor length x leak rate (env=long, 4 x 3 = 12 jobs):
#   python -m pipelines.evaluate -m sweep=delay hydra/launcher=joblib
# The basic sweeper takes a cartesian product, so the horizon cannot follow each scale; it is
# fixed at what the longest corridor needs at cruise speed, 38 + 150 * (5 - 1) / 17 ~ 74 steps
# (env A: 38, B: 46, long: 56 by the same rule), plus a margin.
defaults:
  - override /env: long

env:
  horizon: 76              # [steps]

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      env.corridor_scale: 2.5,3.0,4.0,5.0
      model.nodes.reservoir.lr: 0.2,0.5,1.0
