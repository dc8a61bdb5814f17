# @package _global_
# Best controller found (docs/experiments.md): the test protocol is untouched (geometry,
# horizons, test sensor noise 0.01 / 0.05, actuator noise, robot sensors and limits, 10
# reservoirs x 30 runs, 500 units); only how the controller is trained changes.
# Effects below: full protocol, seed 0, "mean16" = mean of the 16 table entries (paper
# settings: 0.769, B 3-sensor mean 0.33, B3 @1 % R 0.31 < paper 0.33); "alone" = that lever
# changed from the paper settings. Together (seeds 0/1/2): mean16 0.994 / 0.990 / 0.996, every
# entry >= the paper's, all 7-sensor entries 1.00, B 3-sensor 0.92-0.99.
# Training sensor noise stays the paper's 0.05 (0.01 helps alone, 0.769 -> 0.824, but adds
# nothing on top of DART 15 + lr 0.5 + 100 demos: 0.983 -> 0.983 with 0.03).
#   python -m pipelines.paper experiment=best
experiment: best
defaults:
  - override /model: leaky_esn
demonstrator:
  # DART noise-injected demonstrations: executed turn += N(0, 15 deg), labels stay the
  # expert's intended command. Alone: mean16 0.769 -> 0.955, B3 mean 0.33 -> 0.90 (the
  # 3-sensor robot stops crashing in long B: 'neither' 0.60 -> 0.10); 5/8/10/12/20 deg gave
  # 0.805/0.873/0.894/0.925/0.950 (20 deg costs B7: 0.88 min).
  perturb_turn_deg: 15.0
  # 200 balanced demonstrations instead of 50. Alone: mean16 0.769 -> 0.789 (7-sensor
  # min 0.90 -> 0.95); on top of DART 15 + lr 0.5: 0.970 (50) -> 0.983 (100) -> 0.990 (200).
  n_demos: 200
  perturb_speed: 0.0       # speed perturbation: no effect alone (0.767 at 1, 0.769 at 3) or on DART 12 (-0.006)
model:
  nodes:
    reservoir:
      # leaky_esn with lr 0.5 (time constant ~2 steps). Alone: mean16 0.769 -> 0.780
      # (7-sensor cells 0.97-1.00, B3 0.33 -> 0.36; lr 0.3 / 0.7: 0.764 / 0.766); on top of
      # DART 15: 0.955 -> 0.970, B7@5% L 0.94 -> 1.00.
      lr: 0.5
    readout:
      # ridge 1e-5 (default 1e-6): ~8800 noisy samples for 501 features. Alone: 0.769 -> 0.760
      # (no effect); on top of DART 15 + lr 0.5 + 200 demos: 0.990 -> 0.994, B3 0.967 -> 0.985.
      ridge: 1.0e-5
