# Scripted expert: centre-line following up the corridor, one turn into the arm the sign points to.
n_demos: 50                # [1] balanced left/right
cruise_speed: 17.0         # [d.u. per step] speed up the corridor and along the arm
turn_speed: 10.0           # [d.u. per step] speed while the heading is far off the arm (calibrates steps)
turn_lead: 50.0            # [d.u.] turn starts this far before the arm's centre line
heading_gain: 0.8          # [1] turn command per degree of heading error
lateral_gain: 0.5          # [deg per d.u.] heading set-point per d.u. off the centre line
perturb_turn_deg: 0.0      # [deg] DART: sigma of extra executed turn noise; 0 = paper protocol
perturb_speed: 0.0         # [d.u.] DART: sigma of extra executed speed noise; 0 = paper protocol
