# Beyond the paper: any cue-to-turn delay. Sweep env.corridor_scale (and env.horizon) from here;
# horizon grows with the extra corridor length at the expert's cruise speed.
defaults:
  - A
  - _self_
name: long
corridor_scale: 3.0        # [1] junction at y = 438 d.u.
horizon: 56                # [steps]
