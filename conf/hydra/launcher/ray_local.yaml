# Ray (optional extra, in a separate venv: pip install -e '.[ray]' -- the plugin pins
# cloudpickle<3 and ray<3, ~250 MB). `-m hydra/launcher=ray_local ...` starts a Ray on this
# machine; hydra.launcher.ray.init.address=auto (or ray://<head>:10001) joins a running
# cluster, whose jobs need tracking=server (docs/tracking.md). Named ray_local, not ray: a file
# named like the plugin's own node would trigger Hydra's deprecated schema matching.
defaults:
  - ray
  - _self_

ray:
  init:
    address: null
    num_cpus: null           # null: every core of this machine when starting a local Ray
    include_dashboard: false
  remote:
    num_cpus: 1              # one core per job; BLAS is pinned to 1 thread per worker
