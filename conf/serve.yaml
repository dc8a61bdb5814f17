# Stage `serve`: a controller server — robots (or other simulators) connect over TCP and
# step trained controllers in real time, one session per robot (docs/serve.md).
defaults:
  - config_schema
  - env: A
  - robot: sensors7
  - demonstrator: default
  - trainer: default
  - evaluator: default
  - protocol: paper
  - model: esn
  - tracking: default
  - limits: default
  - world: null            # world=standstill: the sign lit during the warm-up too (docs/calibration.md)
  - experiment: null
  - sweep: null
  - debug: null
  - override hydra/job_logging: tmaze
  - override hydra/callbacks: mlflow
  - override hydra/help: tmaze
  - _self_

stage: serve
seed: 0                    # the one seed every random stream is derived from
study: tmaze               # MLflow experiment name
force: true                # a server always serves: never "reuse" an earlier serve run

# One folder per launching process (see conf/evaluate.yaml).
hydra:
  help:
    header: |-
      tmaze serve: trained controllers (inputs.controllers) behind a TCP socket
      (serve.host:serve.port), stepped in real time, one session per robot; runs until
      SIGTERM or Ctrl-C (protocol: docs/serve.md).
  run:
    dir: outputs/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
  sweep:
    dir: multirun/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S}_${oc.env:TMAZE_LAUNCH_ID}
    subdir: ${hydra.job.num}
inputs:
  demos: null              # unused by serve
  controllers: ???          # what to serve (required): train run id, runs:/<id>/controllers, models:/<model id | name/version | name@alias>, or a controllers/ folder

serve:
  host: 127.0.0.1          # this machine only; 0.0.0.0 listens on every interface (set a token)
  port: 5757               # 0 = any free port; the address is written to <output dir>/endpoint
  engine: batched          # batched (one vectorised step for all waiting sessions) | reference (per-session reservoirpy Model.step)
  reservoir: all           # which of the source's controllers: all | best (lowest training nrmse_turn, recorded in the product) | an index 0..n-1; one chosen is served as controller 0
  max_sessions: 10000      # [1] open sessions across all connections
  max_connections: 64      # [1] open client connections
  max_pending_connections: 16  # [1] of those, at most this many before HELLO; a new connection beyond it evicts the oldest one still without HELLO (docs/serve.md)
  hello_timeout_s: 5       # [s] a connection that has not completed HELLO (with the token, if one is set) this long after it connected is closed
  max_sessions_per_connection: 1000  # [1] open sessions one connection may hold (more: a SESSION_LIMIT error reply)
  idle_timeout_s: 600      # [s] a session unused this long is closed (and a silent connection without sessions)
  max_message_bytes: 4194304  # [bytes] longest message taken; longer ones get a TOO_LARGE error reply
  token_env: TMAZE_SERVE_TOKEN  # environment variable whose value clients must send (unset/empty: no token)
  require_token: false     # true: refuse to start unless that variable is set
  report_interval_s: 60    # [s] log the counters to MLflow this often while serving (0 = only at stop)
  realtime_priority: 0     # 0 = the default scheduler; 1..99 = run the server SCHED_FIFO at this priority (needs CAP_SYS_NICE or ulimit -r): no waiting for a busy core
  busy_poll_s: 0.001       # [s] keep polling this long after each request before sleeping (0 = sleep at once): a quiet machine wakes a sleeping process in ~0.3 ms; where more processes want the cores than there are, 0 may do better (docs/serve.md)
