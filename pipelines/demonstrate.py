"""Stage `demonstrate`: record the scripted expert's demonstrations.

python -m pipelines.demonstrate env=A robot=sensors7 seed=0 demonstrator.n_demos=200
"""

from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import stage_main
from tmaze.stages import demonstrate, product_tags
from tmaze.tracking import StageRun


@stage_main("demonstrate", objective="steps_mean")
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    summary = demonstrate(cfg, out)
    run.set_tags(product_tags(cfg, "demonstrate"))
    run.log_metrics(summary)
    for name in ("demos.npz", "summary.json", "demos_trajectories.png", "demo_episode.png"):
        run.log_artifacts(out / name)
    return summary["steps_mean"]


if __name__ == "__main__":
    main()
