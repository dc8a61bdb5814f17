# The paper's proposal (§V): an ESN whose time scale adapts, unsupervised and online, to the
# input flow -- a small leak (long memory) while the sensors vary slowly (driving straight
# along the corridor), a large one when they change fast (turns, junction). Per step
# lr_t = lr_min + (lr_max - lr_min) z / (1 + z), z = ||u_t - u_{t-1}|| / (sensitivity * s_t),
# s_t the running mean of ||u_t - u_{t-1}|| (docs/adaptive.md); everything else as esn.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector. Reservoir nodes without a seed get one derived from the run seed.
name: adaptive_esn
nodes:
  reservoir:
    _target_: tmaze.models.nodes.adaptive.AdaptiveReservoir
    units: 500
    sr: 0.9
    lr_min: 0.05  # constant input: time constant ~20 steps
    lr_max: 1.0  # abrupt change: esn's memoryless update
    scale_rate: 0.05  # running scale over ~20 steps
    sensitivity: 1.0  # a change of 1x the usual one puts lr half-way
    input_scaling: 0.1
    input_connectivity: 0.2
    rc_connectivity: 0.1
  readout:
    _target_: reservoirpy.nodes.Ridge
    # Leaky (smooth, correlated) states as in leaky_esn: its ridge until tuned on real demos.
    ridge: 1.0e-4
edges:
  - [input, reservoir]
  - [reservoir, readout]
