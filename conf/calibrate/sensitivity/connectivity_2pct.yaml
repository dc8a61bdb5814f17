# @package _global_
# A sparser reservoir (connectivity 0.02).
model:
  nodes:
    reservoir:
      rc_connectivity: 0.02
