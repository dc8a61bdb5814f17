# The paper's ESN with leaky-integrator units: x(t+1) = (1 - lr) x(t) + lr tanh(W x + Win u).
# lr = 0.3 low-pass filters the state (time constant ~1/lr = 3 steps), so the sign seen early
# in the corridor is remembered longer than with the paper's lr = 1; everything else as esn.
# A graph: named nodes (each a _target_, built once) and edges [src, dst] or [src, dst, delay];
# "input" is the sensor vector. Reservoir nodes without a seed get one derived from the run seed.
name: leaky_esn
nodes:
  reservoir:
    _target_: reservoirpy.nodes.Reservoir
    units: 500
    sr: 0.9
    lr: 0.3
    input_scaling: 0.1
    input_connectivity: 0.2
    rc_connectivity: 0.1
  readout:
    _target_: reservoirpy.nodes.Ridge
    # Targets are command / [15 deg, 17 d.u.] (order 1); ~50 episodes x 38-46 post-warm-up
    # steps ~ 2000 samples for 501 features. Leaky states are smooth and strongly correlated,
    # so this readout is worse conditioned than esn's: on a random-walk check (50 x 58 steps,
    # 14 inputs) held-out NRMSE of the turn was 1.25 / 0.90 / 0.54 at ridge 1e-8 / 1e-6 /
    # 1e-4 while training NRMSE only rose 0.09 -> 0.12. 1e-4 until tuned on real demos.
    ridge: 1.0e-4
edges:
  - [input, reservoir]
  - [reservoir, readout]
