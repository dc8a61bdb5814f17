# @package _global_
# Ridge 1e-9: plain least squares.
model:
  nodes:
    readout:
      ridge: 1.0e-9
