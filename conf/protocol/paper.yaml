# The paper's statistics: 10 reservoirs x 30 runs per cell, cells = env x sensors x test noise.
reservoirs: 10
runs_per_reservoir: 30
envs: [A, B]
sensors: [3, 7]
noises: [0.01, 0.05]
split: test                # test | validation: validation episodes have their own seed stream (tuning)
