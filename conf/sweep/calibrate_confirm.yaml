# @package _global_
# Calibration confirmation (docs/calibration.md §I.3): one world of the search (named by its
# overrides) on four further calibration seeds;
#   python -m experiments.calibrate confirm --parent calibrate_search
# prints one such command for each of the search's six best worlds, e.g.
#   python -m pipelines.paper -m sweep=calibrate_confirm +calibrate/sign=sign_40-60 \
#       +calibrate/sensors=cone_10deg +calibrate/collision=back3_turn5
# and the search and its confirmations are ranked on all their seeds together by
#   python -m experiments.calibrate report --parent calibrate_search --parent <confirm run id> ...
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 1002,1003,1004,1005
