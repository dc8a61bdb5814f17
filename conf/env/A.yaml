# Environment A of the paper (Fig. 3): main corridor 150 d.u. from the bottom wall to the junction.
# Every length is in distance units [d.u.], angles in degrees, time in steps.
name: A
corridor_left_x: 300.0     # [d.u.] left wall of the main corridor; left arm is x < this
corridor_right_x: 400.0    # [d.u.] right wall of the main corridor; right arm is x > this
corridor_length: 150.0     # [d.u.] bottom wall (y = 0) to the junction, before scaling
corridor_scale: 1.0        # [1] junction_y = corridor_length * corridor_scale
arm_width: 100.0           # [d.u.] arms span y in [junction_y, junction_y + arm_width]
arm_left_end_x: 50.0       # [d.u.] end wall of the left arm (goal G1 side)
arm_right_end_x: 650.0     # [d.u.] end wall of the right arm (goal G2 side)
sign_y_min: 50.0           # [d.u.] the red sign covers this stretch of one corridor wall
sign_y_max: 100.0          # [d.u.]
wall_hue: 0.6666666666666666  # [1] normalised HSV hue of the walls (blue, 240 deg)
sign_hue: 0.0              # [1] normalised HSV hue of the sign (red, 0 deg)
start_x: 350.0             # [d.u.] nominal start, centre of the corridor
start_y: 40.0              # [d.u.]
start_heading_deg: 90.0    # [deg] 0 = +x, counter-clockwise positive; 90 faces up the corridor
start_jitter_xy: 10.0      # [d.u.] uniform ± on x and on y
start_jitter_heading_deg: 15.0  # [deg] uniform ± on the heading
warmup_steps: 20           # [steps] stand-still steps; sensors read, robot does not move
horizon: 38                # [steps] driving steps after the warm-up (paper: 38 in A)
goal_depth: 35.0           # [d.u.] goal G1/G2 reached this close to an arm's end wall (calibrates expert steps)
