# Beyond the paper: any cue-to-turn delay. Sweep env.corridor_scale from here; the horizon
# follows it (an explicit env.horizon=... still wins).
defaults:
  - A
  - _self_
name: long
corridor_scale: 3.0        # [1] junction at y = 438 d.u.
# [steps] A's 38 plus the extra corridor, 146 * (scale - 1) d.u., at the expert's cruise speed
# (17 d.u. per step) with 20 % slack for a controller slower than the expert (B's is ~7 %
# slower: 37.6 against 35.0 steps to the goal): ceil(38 + 1.2 * 146 * (scale - 1) / 17)
# (tmaze.config.corridor_horizon) -- 1x 38, 2x 49, 3x 59, 5x 80, 7x 100, 10x 131. A fixed
# horizon sized for the longest corridor would leave the short ones tens of steps after the
# goal. (B keeps the paper's 46, one step under this rule's 47 without slack.)
horizon: ${tmaze.horizon:38,${.corridor_scale},${.corridor_length},17.0,1.2}
