"""Stage `evaluate`: one table cell — closed-loop test of a train run's controllers.

    python -m pipelines.evaluate env=B robot=sensors7 evaluator.sensor_noise=0.05 \
        [inputs.controllers=<train run id | controllers folder>]
    python -m pipelines.evaluate evaluator.engine=remote evaluator.endpoint=tcp://127.0.0.1:5757

By default it tests the latest finished train run of the experiment with the same seed, env,
robot, demonstrator, model, trainer and protocol.reservoirs, or trains the controllers itself
(logging them as MLflow models) if there is none. Its numbers equal the paper stage's cell.
With ``evaluator.engine=remote`` the controllers are a running ``pipelines.serve``'s and
only the simulator runs here, step by step over the socket; the tables are the same.
"""

import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import progress_enabled, stage_main
from tmaze.protocol import cell_metrics, train_controllers
from tmaze.serve.client import remote_tags
from tmaze.stages import (
    CELL_OUTPUTS,
    CONTROLLERS_DIR,
    TABLE_FILES,
    RemoteControllers,
    cell_name,
    connect_remote,
    describe,
    evaluate,
    load_controllers_input,
    training_means,
)
from tmaze.tracking import StageRun

log = logging.getLogger(__name__)


@stage_main(
    "evaluate",
    objective="success_overall",
    consumes={CONTROLLERS_DIR: load_controllers_input},
    results=TABLE_FILES,
    prestart=connect_remote,  # a remote engine's server is checked before the run opens
)
def main(cfg: DictConfig, run: StageRun, out: Path, started: RemoteControllers) -> float:
    progress = progress_enabled()
    if started.server is not None:  # the controllers stay on the server; the simulator runs here
        controllers = started.controllers
        run.set_tags(remote_tags(started.server))
    else:
        controllers = run.inputs.get(CONTROLLERS_DIR)
    if controllers is None:
        log.info("no matching train run: training the controllers here")
        trained = train_controllers(cfg, progress=progress)
        controllers = [t.controller for t in trained]
        logged = run.log_controllers(cfg, trained)
        run.log_made_inputs(cfg, [logged] if logged is not None else [])  # the Dataset column
        run.log_metrics(training_means([t.metrics for t in trained]))
    cell, _ = evaluate(cfg, controllers, out, progress=progress)
    started.cancel()
    run.log_results(cell_metrics(cell))  # headline metrics; the rest in difficulty.json
    run.log_table([cell], "tables/success.json")
    for name in CELL_OUTPUTS:
        run.log_artifacts(out / name)
    run.describe(
        f"{describe('evaluate', cfg)} {cell_name(cell)}: success left {cell['left']:.0%}, "
        f"right {cell['right']:.0%}."
    )
    return cell["overall"]


if __name__ == "__main__":
    main()
