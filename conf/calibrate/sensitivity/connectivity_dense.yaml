# @package _global_
# A dense reservoir (connectivity 1.0).
model:
  nodes:
    reservoir:
      rc_connectivity: 1.0
