"""Stage `serve`: trained controllers behind a TCP socket, stepped in real time by robots.

    python -m pipelines.serve inputs.controllers=<train run id | models:/… | runs:/… | folder> \
        [serve.host=127.0.0.1] [serve.port=5757]

Each client connection opens sessions (one per robot, reservoir state x = 0) and sends their
sensor vectors every control step; the server steps every waiting session together and
replies with (turn, speed). Runs until SIGTERM or Ctrl-C, then ends its MLflow run FINISHED
with the sessions served, robot-steps and latency percentiles. Protocol: docs/serve.md.
"""

import json
import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import stage_main
from tmaze.serve.stage import (
    Listening,
    listen_first,
    load_served_controllers,
    open_server,
    serve_until_signal,
    server_tags,
)
from tmaze.stages import CONTROLLERS_DIR
from tmaze.tracking import StageRun

log = logging.getLogger(__name__)


@stage_main(
    "serve",
    objective="robot_steps",
    consumes={CONTROLLERS_DIR: load_served_controllers},
    results=["serve_stats.json"],
    prestart=listen_first,
)
def main(cfg: DictConfig, run: StageRun, out: Path, started: Listening) -> float:
    server = open_server(cfg, run.inputs[CONTROLLERS_DIR], started)
    run.set_tags(server_tags(server))
    run.describe(f"serve: {server.info.n_controllers} controllers on {server.endpoint}.")

    def report(metrics: dict[str, float]) -> None:
        run.log_metrics(metrics, step=int(metrics["uptime_s"]))

    stats, stopped_by = serve_until_signal(server, out, report)
    metrics = stats.metrics()
    run.set_tags({"tmaze.serve.stopped_by": stopped_by or "stop()"})
    run.log_metrics(metrics, step=int(metrics["uptime_s"]))
    (out / "serve_stats.json").write_text(json.dumps(metrics, indent=2))
    run.log_artifacts(out / "serve_stats.json")
    run.describe(
        f"serve: {server.info.n_controllers} controllers on {server.endpoint}; "
        f"{stats.sessions_opened} sessions, {stats.robot_steps} robot-steps."
    )
    log.info("served %d sessions, %d robot-steps", stats.sessions_opened, stats.robot_steps)
    return metrics["robot_steps"]


if __name__ == "__main__":
    main()
