# Feed-forward baseline: a ridge readout of the current sensor vector only, [u; 1], no
# reservoir and so no memory. It can follow the corridor but cannot remember which side the
# sign was on once past it, so it should be near 50 % correct: the control for the paper's
# claim that the reservoir's fading memory solves the road sign problem.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector.
name: no_memory
nodes:
  readout:
    _target_: reservoirpy.nodes.Ridge
    # Only 7 or 15 features for ~2000 samples: well conditioned, so the ridge barely matters;
    # 1e-6 keeps it a plain least-squares fit like the paper's readout.
    ridge: 1.0e-6
edges:
  - [input, readout]
