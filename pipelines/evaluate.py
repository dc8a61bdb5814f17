"""Stage `evaluate`: one table cell — closed-loop test of a train run's controllers.

    python -m pipelines.evaluate env=B robot=sensors7 evaluator.sensor_noise=0.05 \
        [inputs.controllers=<train run id | controllers folder>]

By default it tests the latest finished train run with the same seed, env, robot,
demonstrator, model and trainer, or trains the ``protocol.reservoirs`` controllers itself
(logging them as MLflow models) if there is none. Its numbers equal the paper stage's cell.
"""

import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import stage_main
from tmaze.models.store import load_controllers
from tmaze.protocol import cell_metrics, train_controllers
from tmaze.stages import CONTROLLERS_DIR, check_controllers_fit, evaluate, upstream_product
from tmaze.tracking import StageRun

log = logging.getLogger(__name__)


@stage_main("evaluate", objective="overall")
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    found = upstream_product(cfg, cfg.inputs.controllers, "train", CONTROLLERS_DIR)
    if found is not None:
        controllers = load_controllers(found.path, found.expected_sha256)
        check_controllers_fit(controllers, cfg, found.source)
        run.set_tags({"tmaze.controllers": found.source})
    else:
        log.info("no matching train run: training the controllers here")
        trained = train_controllers(cfg)
        controllers = [t.controller for t in trained]
        for r, t in enumerate(trained):
            run.log_metrics({f"train_{k}": v for k, v in t.metrics.items()}, step=r)
            run.log_controller(t.controller, f"controller_{r}", t.demos.inputs[0])
    cell, _ = evaluate(cfg, controllers, out)
    run.log_metrics(cell_metrics(cell))
    run.log_table([cell], "tables/success.json")
    for name in ("tables.json", "episodes.npz", "episode.png", "final_positions.png"):
        run.log_artifacts(out / name)
    return cell["overall"]


if __name__ == "__main__":
    main()
