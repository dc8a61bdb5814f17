# @package _global_
# Calibration sensitivity (docs/calibration.md §I.4): from the calibrated world (conf/
# defaults), each choice moved alone (conf/calibrate/sensitivity/, 26 worlds), full paper
# protocol on calibration seeds 1000-1003 (104 jobs):
#   python -m pipelines.paper -m sweep=calibrate_sensitivity
#   python -m experiments.calibrate report --parent calibrate_sensitivity
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +calibrate/sensitivity: >-
        calibrated,sign_lit_from_start,demos_full_horizon,
        expert_turns_by_pose,expert_turns_and_stops_by_pose,expert_turns_at_opening,
        failed_expert_runs_kept,sign_5_longer,sign_5_shorter,sign_10_higher,sign_50-100,
        start_y_40,corridor_80_wide,corridor_120_wide,robot_radius_15,empty_hue_red,
        ridge_1e-9,ridge_1e-4,connectivity_dense,connectivity_2pct,
        sensors_cone_20deg,sensors_cone_10deg,sensors_single_ray,
        collision_back3_turn5,collision_back10_turn10,before_calibration
      seed: 1000,1001,1002,1003
