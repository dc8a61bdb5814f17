"""Stage `train`: fit the ``protocol.reservoirs`` controllers of one (env, sensors) pair.

    python -m pipelines.train env=A robot=sensors7 model=esn [inputs.demos=<run id | path>]

Controller 0 trains on a demonstrate run's dataset: ``inputs.demos``, or by default the latest
finished demonstrate run with the same seed, env, robot and demonstrator. The others (and
controller 0 when there is no such run) collect their own demonstrations, on the same streams
the paper stage uses, so the controllers equal the paper stage's.
"""

import logging
from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import stage_main
from tmaze.products import manifest_sha256
from tmaze.stages import (
    CONTROLLERS_DIR,
    DATASET_DIR,
    PRODUCT_SHA_TAG,
    check_dataset_fits,
    load_dataset,
    product_tags,
    train,
    upstream_product,
)
from tmaze.tracking import StageRun

log = logging.getLogger(__name__)


@stage_main("train", objective="nrmse_turn")
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    found = upstream_product(cfg, cfg.inputs.demos, "demonstrate", DATASET_DIR)
    demos = None
    if found is None:
        log.info("no matching demonstrate run: every controller collects its own demonstrations")
    else:
        demos = load_dataset(found.path, found.expected_sha256)
        check_dataset_fits(demos, cfg, found.source)
    trained, metrics = train(cfg, demos, out)
    sha = manifest_sha256(out / CONTROLLERS_DIR)
    run.set_tags(
        {
            "tmaze.demos": "" if found is None else found.source,
            **product_tags(cfg, "train"),
            PRODUCT_SHA_TAG + CONTROLLERS_DIR: sha,
        }
    )
    run.log_metrics(metrics)
    for r, t in enumerate(trained):
        run.log_metrics({f"controller_{k}": v for k, v in t.metrics.items()}, step=r)
        run.log_controller(t.controller, f"controller_{r}", t.demos.inputs[0])
    run.log_artifacts(out / CONTROLLERS_DIR, artifact_path=CONTROLLERS_DIR)
    run.log_artifacts(out / "metrics.json")
    return metrics["nrmse_turn"]


if __name__ == "__main__":
    main()
