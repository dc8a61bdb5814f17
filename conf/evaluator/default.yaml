# Closed-loop test of a trained controller.
sensor_noise: 0.01         # [1] sigma of sensor noise in the test (paper: 0.01 or 0.05)
engine: batched            # batched | reference (per-episode reservoirpy Model.step) | remote (a server)
dtype: float64             # float64 | float32 (batched engine only)
endpoint: null             # tcp://host:port of a running `python -m pipelines.serve` (engine=remote)
