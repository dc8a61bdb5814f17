# Scripted expert: centre-line following up the corridor, one turn into the arm the sign points to.
n_demos: 50                # [1] balanced left/right
cruise_speed: 17.0         # [d.u. per step] speed up the corridor and along the arm
turn_speed: 10.0           # [d.u. per step] speed while the heading is far off the arm (calibrates steps)
turn_cue: front            # pose | front | opening: what starts the turn (see tmaze/demonstrator.py)
turn_distance: 100.0       # [d.u.] pose / front: turn once the wall ahead is this close
opening_distance: 130.0    # [d.u.] opening: turn once the goal-side sensor reads farther than this
goal_cue: front            # pose | front: arrived when the arm's end wall reads within env.goal_depth
heading_gain: 0.8          # [1] turn command per degree of heading error
lateral_gain: 0.5          # [deg per d.u.] heading set-point per d.u. off the centre line
end_at_goal: true          # a demonstration ends at the goal: no stand-still samples after it
only_correct: true         # an episode in which the expert misses its goal is no example: replaced
perturb_turn_deg: 0.0      # [deg] DART: sigma of extra executed turn noise; 0 = paper protocol
perturb_speed: 0.0         # [d.u.] DART: sigma of extra executed speed noise; 0 = paper protocol
