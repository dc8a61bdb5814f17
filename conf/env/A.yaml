# Environment A of the paper (Fig. 3), calibrated to what the paper states (docs/calibration.md).
# Every length is in distance units [d.u.], angles in degrees, time in steps.
name: A
corridor_left_x: 300.0     # [d.u.] left wall of the main corridor; left arm is x < this (paper: "abscissa (300)")
corridor_right_x: 400.0    # [d.u.] right wall of the main corridor; right arm is x > this
corridor_length: 146.0     # [d.u.] bottom wall (y = 0) to the junction: B's extra corridor = 34.9 - 26.3 = 8.6 expert steps of 17 d.u.
corridor_scale: 1.0        # [1] junction_y = corridor_length * corridor_scale
arm_width: 100.0           # [d.u.] arms span y in [junction_y, junction_y + arm_width]
arm_left_end_x: 50.0       # [d.u.] end wall of the left arm (goal G1 side)
arm_right_end_x: 650.0     # [d.u.] end wall of the right arm (goal G2 side)
sign_y_min: 40.0           # [d.u.] the red sign covers this stretch of one corridor wall (calibrated: the search
sign_y_max: 60.0           # [d.u.]  in experiments/calibrate.py; seen while driving, lost >= 5 steps before the turn)
sign_lit_from: drive       # the light sign comes on with the drive ("a temporal sign ... received while driving");
                           #   start: lit during the 20-step stand-still too (the stand-still world, env.sign_lit_from=start)
wall_hue: 0.6666666666666666  # [1] normalised HSV hue of the walls (blue, 240 deg)
sign_hue: 0.0              # [1] normalised HSV hue of the sign (red, 0 deg)
start_x: 350.0             # [d.u.] nominal start, centre of the corridor
start_y: 20.0              # [d.u.] "at the bottom of the longest corridor": the lowest start whose jitter keeps the robot off the wall
start_heading_deg: 90.0    # [deg] 0 = +x, counter-clockwise positive; 90 faces up the corridor
start_jitter_xy: 10.0      # [d.u.] uniform ± on x and on y
start_jitter_heading_deg: 15.0  # [deg] uniform ± on the heading
warmup_steps: 20           # [steps] stand-still steps; sensors read, robot does not move
horizon: 38                # [steps] driving steps after the warm-up (paper: 38 in A)
goal_depth: 35.0           # [d.u.] goal G1/G2: the arm's end wall this close (calibrates the expert's 26.3 / 34.9 steps)
