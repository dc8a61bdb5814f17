"""Stage `demonstrate`: record the scripted expert's demonstrations.

python -m pipelines.demonstrate env=A robot=sensors7 seed=0 demonstrator.n_demos=200
"""

from omegaconf import DictConfig

from tmaze import tracking
from tmaze.app import output_dir, stage_main
from tmaze.stages import demonstrate, product_tags


@stage_main("demonstrate")
def main(cfg: DictConfig) -> float:
    out = output_dir()
    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "demonstrate", out) as run:
        if run.reused:
            return run.metrics()["steps_mean"]
        summary = demonstrate(cfg, out)
        run.set_tags(product_tags(cfg, "demonstrate"))
        run.log_metrics(summary)
        for name in ("demos.npz", "summary.json", "demos_trajectories.png", "demo_episode.png"):
            run.log_artifacts(out / name)
        return summary["steps_mean"]


if __name__ == "__main__":
    main()
