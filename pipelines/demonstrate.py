"""Stage `demonstrate`: record the scripted expert's demonstrations.

python -m pipelines.demonstrate env=A robot=sensors7 seed=0 demonstrator.n_demos=200
"""

from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import stage_main
from tmaze.products import manifest_sha256
from tmaze.stages import DATASET_DIR, PRODUCT_SHA_TAG, demonstrate, product_tags
from tmaze.tracking import StageRun


@stage_main("demonstrate", objective="steps_mean")
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    summary = demonstrate(cfg, out)
    sha = manifest_sha256(out / DATASET_DIR)
    run.set_tags({**product_tags(cfg, "demonstrate"), PRODUCT_SHA_TAG + DATASET_DIR: sha})
    run.log_metrics(summary)
    run.log_artifacts(out / DATASET_DIR, artifact_path=DATASET_DIR)
    for name in ("summary.json", "demos_trajectories.png", "demo_episode.png"):
        run.log_artifacts(out / name)
    return summary["steps_mean"]


if __name__ == "__main__":
    main()
