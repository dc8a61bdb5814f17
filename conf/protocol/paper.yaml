# The paper's statistics: 10 reservoirs x 30 runs per cell, cells = env x sensors x test noise.
reservoirs: 10
runs_per_reservoir: 30
envs: [A, B]
sensors: [3, 7]
noises: [0.01, 0.05]
split: test                # test | validation: validation episodes have their own seed stream (tuning)
workers: 0                #  processes running the (env, sensors) pairs side by side; 0 = one per core (results do not depend on it)
