# @package _global_
# Calibration search (docs/calibration.md §I.3): the choices the paper leaves open -- sign
# position and length x sensor model x collision rule (conf/calibrate/{sign,sensors,collision}/,
# 16 x 3 x 2 = 96 worlds) -- full paper protocol on calibration seeds 1000, 1001 (192 jobs):
#   python -m pipelines.paper -m sweep=calibrate_search
#   python -m experiments.calibrate report --parent calibrate_search    # scored against the paper
#   python -m experiments.calibrate confirm --parent calibrate_search   # the confirmation sweeps
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +calibrate/sign: >-
        sign_20-40,sign_20-45,sign_20-55,sign_20-70,
        sign_30-50,sign_30-55,sign_30-65,sign_30-80,
        sign_40-60,sign_40-65,sign_40-75,sign_40-90,
        sign_50-70,sign_50-75,sign_50-85,sign_50-100
      +calibrate/sensors: cone_20deg,cone_10deg,single_ray
      +calibrate/collision: back3_turn5,back10_turn10
      seed: 1000,1001
