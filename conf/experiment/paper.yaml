# @package _global_
# The protocol exactly as published (Antonelo et al. 2008): the defaults already are the
# paper's (esn: 500 units, sr 0.9, lr 1.0, input_scaling 0.1; 50 demonstrations; training
# sensor noise 0.05; actuator noise N(0, 2 deg) / N(0, 0.5 d.u.) in demonstrations and tests).
# The only thing restated here: the demonstrations carry the published actuator noise and no
# extra (DART) perturbation.
#   python -m pipelines.paper experiment=paper
experiment: paper
demonstrator:
  perturb_turn_deg: 0.0    # [deg] no noise injection beyond the robot's actuator noise
  perturb_speed: 0.0       # [d.u.] idem
