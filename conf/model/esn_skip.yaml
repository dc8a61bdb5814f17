# The paper's ESN plus a skip connection: the readout is a linear map of [u; x; 1], so the
# reactive part of the task (steer away from walls) can come straight from the sensors and
# the reservoir only has to supply the memory of the sign.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector. Reservoir nodes without a seed get one derived from the run seed.
name: esn_skip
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
    # Targets are command / [15 deg, 17 d.u.]; ~2000 samples for 6 or 14 + 500 features.
    # 1e-6 as esn so the two differ only by the skip; the raw inputs add few, well-scaled
    # columns (random-walk check: NRMSE within 0.005 of esn's at every ridge 1e-8..1e-2).
    ridge: 1.0e-6
edges:
  - [input, reservoir]
  - [input, readout]       # readout features: [u (sensors), x (reservoir)] in this order
  - [reservoir, readout]
