# Robot with 3 sensor positions at -90, 0, +90 deg (6 inputs: 3 distances, 3 colours).
n_sensors: 3               # [1]
fov_deg: 180.0             # [deg] positions spread evenly over [-fov/2, +fov/2] of the heading
aperture_deg: 10.0         # [deg] each position is a cone this wide ... (calibrated; docs/calibration.md)
rays_per_sensor: 3         # [1] ... sampled by this many rays; the nearest hit is reported
radius: 10.0               # [d.u.] body radius; distance readings start at the body surface
sensor_range: 300.0        # [d.u.] distance reading = min(d / range, 1)
empty_hue: 1.0             # [1] colour reading when nothing is within range
sensor_noise: 0.05         # [1] sigma of Gaussian noise on every reading (training data: 5 %)
max_turn_deg: 15.0         # [deg per step] turn command clipped to [-15, 15]
min_speed: 0.0             # [d.u. per step]
max_speed: 17.0            # [d.u. per step] speed command clipped to [0, 17]
turn_noise_deg: 2.0        # [deg] sigma of actuator noise on the executed turn
speed_noise: 0.5           # [d.u.] sigma of actuator noise on the executed speed
collision_step_back: 3.0   # [d.u.] "a step back": a collision undoes the move and steps back this far (calibrated)
collision_turn_deg: 5.0    # [deg] "and a small change on the direction of movement", away from the wall (calibrated)
