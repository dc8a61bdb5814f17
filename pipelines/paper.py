"""Stage `paper`: the full protocol of the paper's Tables I and II, one nested run per cell.

python -m pipelines.paper                     # embedded defaults (= experiment=paper)
python -m pipelines.paper experiment=best     # our improved training, same test protocol
python -m pipelines.paper protocol.reservoirs=3 protocol.runs_per_reservoir=10  # quick
"""

from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from tmaze.app import check_paper_cells, stage_main
from tmaze.protocol import cell_metrics
from tmaze.stages import cell_name, mean_success, run_protocol
from tmaze.tracking import StageRun


@stage_main("paper", objective="mean_success", precheck=check_paper_cells)
def main(cfg: DictConfig, run: StageRun, out: Path) -> float:
    def log_cell(cell: dict, trained: list, fresh: bool) -> None:
        params = {"env": cell["env"], "sensors": cell["sensors"], "noise": cell["noise"]}
        with run.nested(cell_name(cell), params) as child:
            child.log_metrics(cell_metrics(cell))
            for r, t in enumerate(trained):
                child.log_metrics({f"train_{k}": v for k, v in t.metrics.items()}, step=r)
        if fresh:  # each controller once, on the stage run, by the cell pair that trained it
            for r, t in enumerate(trained):
                name = f"controller_{cell['env']}{cell['sensors']}_{r}"
                run.log_controller(t.controller, name, t.demos.inputs[0])

    cells = run_protocol(cfg, list(HydraConfig.get().overrides.task), out, log_cell)
    run.log_artifacts(out, artifact_path="outputs")
    run.log_metrics({"mean_success": mean_success(cells)})
    run.log_metrics(
        {
            f"{cell_name(c)}.{k}".replace(" ", "_"): v
            for c in cells
            for k, v in cell_metrics(c).items()
        }
    )
    run.log_table(cells, "tables/success.json")
    return mean_success(cells)


if __name__ == "__main__":
    main()
