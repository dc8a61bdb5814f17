"""Stage `demonstrate`: record the scripted expert's demonstrations.

python -m pipelines.demonstrate env=A robot=sensors7 seed=0 demonstrator.n_demos=200
"""

from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import progress_enabled, stage_main
from tmaze.products import manifest_sha256
from tmaze.stages import DATASET_DIR, demonstrate, describe
from tmaze.tracking import StageRun


@stage_main("demonstrate", objective="steps_mean", produces=DATASET_DIR, results=["summary.json"])
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    summary = demonstrate(cfg, out, progress=progress_enabled())
    folder = out / DATASET_DIR
    run.log_product(DATASET_DIR, folder, manifest_sha256(folder))
    run.log_results(summary)  # headline metrics; difficulty.* in difficulty.json
    for name in ("summary.json", "demos_trajectories.png", "demo_episode.png"):
        run.log_artifacts(out / name)
    run.describe(f"{describe('demonstrate', cfg)} Success {summary['success_rate']:.0%}.")
    return summary["steps_mean"]


if __name__ == "__main__":
    main()
