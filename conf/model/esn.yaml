# The paper's echo state network: 500 tanh units, spectral radius 0.9, x(0) = 0, input weights
# -0.1 / +0.1 / 0 with p = 0.1 / 0.1 / 0.8, and a linear readout of [x; 1] fitted by ridge.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector. Reservoir nodes without a seed get one derived from the run seed.
name: esn
nodes:
  reservoir:
    _target_: reservoirpy.nodes.Reservoir
    units: 500
    sr: 0.9
    lr: 1.0
    input_scaling: 0.1
    input_connectivity: 0.2
    rc_connectivity: 0.1
  readout:
    _target_: reservoirpy.nodes.Ridge
    # The paper solves plain least squares; a tiny ridge keeps that fit (targets are
    # command / [15 deg, 17 d.u.], ~2000 samples x 500 states) but makes the solve well posed
    # when states are nearly collinear (tanh units barely driven at input_scaling 0.1).
    ridge: 1.0e-6
edges:
  - [input, reservoir]
  - [reservoir, readout]
