# Environment B of the paper: the main corridor twice as long as A's, 46 driving steps.
defaults:
  - A
  - _self_
name: B
corridor_scale: 2.0        # [1] junction at y = 292 d.u. (the sign stays where it is in A: a longer delay)
horizon: 46                # [steps]
