"""Stage `train`: fit a controller's readout on a demonstrate run's dataset.

    python -m pipelines.train env=A robot=sensors7 model=esn [inputs.demos=<run id | path>]

Without ``inputs.demos`` it takes the latest finished demonstrate run with the same seed,
env, robot and demonstrator, or collects the demonstrations itself if there is none.
"""

import logging

from omegaconf import DictConfig

from tmaze import tracking
from tmaze.app import output_dir, stage_main
from tmaze.demonstrator import Demonstrations
from tmaze.stages import demonstrate, product_tags, train, upstream_artifact

log = logging.getLogger(__name__)


@stage_main("train")
def main(cfg: DictConfig) -> float:
    out = output_dir()
    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "train", out) as run:
        if run.reused:
            return run.metrics()["nrmse_turn"]
        path = upstream_artifact(cfg, cfg.inputs.demos, "demonstrate", "demos.npz")
        if path is None:
            log.info("no matching demonstrate run: collecting the demonstrations here")
            demonstrate(cfg, out / "demos")
            path = out / "demos" / "demos.npz"
        demos = Demonstrations.load(path)
        controller, metrics = train(cfg, demos, out)
        run.set_tags({"tmaze.demos": str(path), **product_tags(cfg, "train")})
        run.log_metrics(metrics)
        run.log_artifacts(out / "controller.pkl")
        run.log_artifacts(out / "metrics.json")
        run.log_controller(controller, "controller", demos.inputs[0])
        return metrics["nrmse_turn"]


if __name__ == "__main__":
    main()
