# The paper's ESN with intrinsic plasticity (reservoirpy's IPReservoir; Schrauwen, Wardermann,
# Verstraeten, Steil & Stroobandt, Neurocomputing 2008): every tanh unit x = tanh(a r + b) adapts
# its gain a and bias b, unsupervised, so that its output over the demonstrations' sensor
# sequences is distributed ~ Normal(mu, sigma). The train stage fits a, b first (epochs passes
# over the demonstration episodes, each from x = 0; tmaze.train.fit_unsupervised), then the
# readout as for esn. Reservoir as esn (500 units, sr 0.9, input weights +-0.1 at p = 0.2, no
# bias: b is the adapted one); the plasticity after reservoirpy's defaults (learning_rate 5e-4,
# one epoch, mu 0) with sigma 0.1, reservoirpy's own tanh example (its default 1.0 asks tanh
# units for a spread they can only reach saturated).
name: ip_esn
nodes:
  reservoir:
    _target_: reservoirpy.nodes.IPReservoir
    units: 500
    sr: 0.9
    lr: 1.0
    input_scaling: 0.1
    input_connectivity: 0.2
    rc_connectivity: 0.1
    bias: 0.0
    activation: tanh
    mu: 0.0
    sigma: 0.1
    learning_rate: 5.0e-4
    epochs: 1
  readout:
    _target_: reservoirpy.nodes.Ridge
    ridge: 1.0e-6
edges:
  - [input, reservoir]
  - [reservoir, readout]
