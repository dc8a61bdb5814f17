# Work budget: a stage whose estimate (tmaze.budget, from the config alone) exceeds a limit is
# refused with one line before it starts; raise a limit to run such a stage anyway, e.g.
#   python -m pipelines.paper demonstrator.n_demos=20000 limits.max_robot_steps=1e9
# The defaults leave ~30x headroom over the largest shipped configuration (experiment=best's
# paper run; see docs/validation.md for the estimates of every shipped stage).
max_robot_steps: 5.0e7        # [robot-steps] demonstrations + readout training + tests
max_operations: 5.0e12        # [1] ray-segment tests + multiply-adds
max_memory_gb: 8.0            # [GB] estimated peak of the largest arrays alive at once
