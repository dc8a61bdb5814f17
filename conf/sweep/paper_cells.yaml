# @package _global_
# The paper's 8 cells (Tables I and II) as 8 jobs:
#   python -m pipelines.evaluate -m sweep=paper_cells [hydra/launcher=joblib]
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      env: A,B
      robot: sensors3,sensors7
      evaluator.sensor_noise: 0.01,0.05
