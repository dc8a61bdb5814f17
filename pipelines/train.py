"""Stage `train`: fit the ``protocol.reservoirs`` controllers of one (env, sensors) pair.

    python -m pipelines.train env=A robot=sensors7 model=esn [inputs.demos=<run id | folder>]

Controller 0 trains on a demonstrate run's dataset: ``inputs.demos``, or by default the latest
finished demonstrate run of the experiment with the same seed, env, robot and demonstrator.
The others (and controller 0 when there is no such run) collect their own demonstrations, on
the same streams the paper stage uses, so the controllers equal the paper stage's.
"""

import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import progress_enabled, stage_main
from tmaze.products import manifest_sha256
from tmaze.stages import (
    CONTROLLERS_DIR,
    DATASET_DIR,
    describe,
    load_demos_input,
    train,
)
from tmaze.tracking import StageRun

log = logging.getLogger(__name__)


@stage_main(
    "train",
    objective="nrmse_turn",
    consumes={DATASET_DIR: load_demos_input},
    produces=CONTROLLERS_DIR,
    results=["metrics.json"],
)
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    demos = run.inputs.get(DATASET_DIR)
    if demos is None:
        log.info("no matching demonstrate run: every controller collects its own demonstrations")
    trained, metrics = train(cfg, demos, out, progress=progress_enabled())
    run.log_controllers(cfg, trained)
    folder = out / CONTROLLERS_DIR
    run.log_product(CONTROLLERS_DIR, folder, manifest_sha256(folder))
    run.log_metrics(metrics)
    run.log_artifacts(out / "metrics.json")
    run.describe(f"{describe('train', cfg)} Training NRMSE turn {metrics['nrmse_turn']:.3f}.")
    return metrics["nrmse_turn"]


if __name__ == "__main__":
    main()
