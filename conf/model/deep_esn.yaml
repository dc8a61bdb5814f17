# Deep ESN: two 250-unit reservoirs in series (same 500 units in total as the paper's ESN);
# the readout sees both layers' states, [x1; x2; 1], so depth adds slower features without
# losing the first layer's. Each reservoir gets its own seed from the run seed (by node name).
# Layer 2's input is layer 1's tanh state (in [-1, 1], not [0, 1]), hence its larger
# input_scaling; its leak 0.5 makes it the slower, longer-memory layer.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector. Reservoir nodes without a seed get one derived from the run seed.
name: deep_esn
nodes:
  reservoir1:
    _target_: reservoirpy.nodes.Reservoir
    units: 250
    sr: 0.9
    lr: 1.0
    input_scaling: 0.1
    input_connectivity: 0.2
    rc_connectivity: 0.1
  reservoir2:
    _target_: reservoirpy.nodes.Reservoir
    units: 250
    sr: 0.9
    lr: 0.5
    input_scaling: 0.3
    input_connectivity: 0.2
    rc_connectivity: 0.1
  readout:
    _target_: reservoirpy.nodes.Ridge
    # Targets are command / [15 deg, 17 d.u.]; ~2000 samples for 501 features, as esn.
    # The leaky second layer is correlated like leaky_esn's (random-walk check: held-out turn
    # NRMSE 0.59 at 1e-6, 0.58 at 1e-4, training 0.111 -> 0.113), so 1e-4 until tuned.
    ridge: 1.0e-4
edges:
  - [input, reservoir1]
  - [reservoir1, reservoir2]
  - [reservoir1, readout]
  - [reservoir2, readout]
