# @package _global_
# Ablation of experiment=best (docs/experiments.md): each lever alone from the paper's
# settings, and each removed from best (conf/calibrate/ablation/, 13 worlds), on validation
# episodes of calibration seeds 1000, 1001 (26 jobs):
#   python -m pipelines.paper -m sweep=calibrate_ablation
#   python -m experiments.calibrate report --parent calibrate_ablation
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      protocol.split: validation
      +calibrate/ablation: >-
        paper,paper_dart,paper_pose_expert,paper_leaky,paper_400_demos,paper_ridge_1e-5,
        best,best_without_dart,best_lr_1,best_50_demos,best_dart_on_sensed_expert,
        best_demos_end_at_goal,paper_expert_stands_at_goal
      seed: 1000,1001
