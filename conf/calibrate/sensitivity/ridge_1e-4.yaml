# @package _global_
# Ridge 1e-4.
model:
  nodes:
    readout:
      ridge: 1.0e-4
