"""Stage `paper`: the full protocol of the paper's Tables I and II, one nested run per cell.

python -m pipelines.paper                     # embedded defaults (= experiment=paper)
python -m pipelines.paper experiment=best     # our improved training, same test protocol
python -m pipelines.paper protocol.reservoirs=3 protocol.runs_per_reservoir=10  # quick
"""

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from tqdm.auto import tqdm

from tmaze import tracking
from tmaze.app import output_dir, stage_main
from tmaze.protocol import cell_metrics, cell_summary, evaluate_controllers, train_controllers
from tmaze.stages import cell_configs, cell_name, write_paper_outputs


@stage_main("paper")
def main(cfg: DictConfig) -> float:
    out = output_dir()
    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "paper", out) as run:
        if run.reused:
            return run.metrics()["mean_success"]
        trained, cells, results, demos, cfgs = {}, [], {}, {}, {}
        for cell_cfg in tqdm(
            cell_configs(cfg, list(HydraConfig.get().overrides.task)), desc="cells"
        ):
            pair = (cell_cfg.env.name, cell_cfg.robot.n_sensors)
            fresh = pair not in trained
            if fresh:  # both noise levels test the same controllers
                trained[pair] = train_controllers(cell_cfg)
            res = evaluate_controllers(cell_cfg, [t.controller for t in trained[pair]])
            cell = cell_summary(*pair, cell_cfg.evaluator.sensor_noise, res)
            name = cell_name(cell)
            with run.nested(
                name, {"env": pair[0], "sensors": pair[1], "noise": cell["noise"]}
            ) as child:
                child.log_metrics(cell_metrics(cell))
                for r, t in enumerate(trained[pair]):
                    child.log_metrics({f"train_{k}": v for k, v in t.metrics.items()}, step=r)
                    if fresh:
                        child.log_controller(t.controller, f"controller_{r}", t.demos.inputs[0])
            cells.append(cell)
            results[name], demos[name], cfgs[name] = res, trained[pair][0].demos, cell_cfg
        for path in write_paper_outputs(cells, results, demos, cfgs, out):
            run.log_artifacts(path)
        mean = sum(c["left"] + c["right"] for c in cells) / (2 * len(cells))
        run.log_metrics({"mean_success": mean})
        run.log_metrics(
            {
                f"{cell_name(c).replace(' ', '_')}.{k}": v
                for c in cells
                for k, v in cell_metrics(c).items()
            }
        )
        run.log_table(cells, "tables/success.json")
        return mean


if __name__ == "__main__":
    main()
