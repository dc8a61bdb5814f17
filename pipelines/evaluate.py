"""Stage `evaluate`: closed-loop test of a train run's controller.

    python -m pipelines.evaluate env=A robot=sensors7 evaluator.sensor_noise=0.05 \
        [inputs.controller=<run id | path>]

Without ``inputs.controller`` it takes the latest finished train run with the same seed, env,
robot, demonstrator, model and trainer, or trains one itself if there is none.
"""

import logging

from omegaconf import DictConfig

from tmaze import tracking
from tmaze.app import output_dir, stage_main
from tmaze.protocol import cell_metrics, train_one
from tmaze.stages import evaluate, load_controller_file, upstream_artifact

log = logging.getLogger(__name__)


@stage_main("evaluate")
def main(cfg: DictConfig) -> float:
    out = output_dir()
    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "evaluate", out) as run:
        if run.reused:
            return run.metrics()["overall"]
        path = upstream_artifact(cfg, cfg.inputs.controller, "train", "controller.pkl")
        if path is None:
            log.info("no matching train run: training the controller here")
            controller = train_one(cfg, reservoir=0).controller
        else:
            controller = load_controller_file(path)
        cell, _ = evaluate(cfg, [controller], out)
        run.log_metrics(cell_metrics(cell))
        run.log_table([cell], "tables/success.json")
        for name in ("tables.json", "episodes.npz", "episode.png", "final_positions.png"):
            run.log_artifacts(out / name)
        return cell["overall"]


if __name__ == "__main__":
    main()
