"""Stage `evaluate`: one table cell — closed-loop test of a train run's controllers.

    python -m pipelines.evaluate env=B robot=sensors7 evaluator.sensor_noise=0.05 \
        [inputs.controllers=<train run id | controllers folder>]

By default it tests the latest finished train run of the experiment with the same seed, env,
robot, demonstrator, model, trainer and protocol.reservoirs, or trains the controllers itself
(logging them as MLflow models) if there is none. Its numbers equal the paper stage's cell.
"""

import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import progress_enabled, stage_main
from tmaze.protocol import cell_metrics, train_controllers
from tmaze.stages import (
    CELL_OUTPUTS,
    CONTROLLERS_DIR,
    cell_name,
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
    results=["tables.json", "tables.md"],
)
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    progress = progress_enabled()
    controllers = run.inputs.get(CONTROLLERS_DIR)
    if controllers is None:
        log.info("no matching train run: training the controllers here")
        trained = train_controllers(cfg, progress=progress)
        controllers = [t.controller for t in trained]
        run.log_controllers(cfg, trained)
        run.log_metrics(training_means([t.metrics for t in trained]))
    cell, _ = evaluate(cfg, controllers, out, progress=progress)
    run.log_metrics(cell_metrics(cell))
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
