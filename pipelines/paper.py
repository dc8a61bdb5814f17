"""Stage `paper`: the full protocol of the paper's Tables I and II, one nested run per cell.

python -m pipelines.paper                     # embedded defaults (= experiment=paper)
python -m pipelines.paper experiment=best     # our improved training, same test protocol
python -m pipelines.paper protocol.reservoirs=3 protocol.runs_per_reservoir=10  # quick
"""

from pathlib import Path

from omegaconf import DictConfig

from tmaze.app import progress_enabled, stage_main
from tmaze.protocol import cell_metrics
from tmaze.search import trial_reporter
from tmaze.stages import (
    TABLE_FILES,
    ProtocolRun,
    cell_configs,
    cell_folder,
    cell_name,
    cell_of,
    describe,
    paper_metrics,
    training_means,
)
from tmaze.tracking import LoggedControllers, StageRun

FIGURES = (
    "fig4_episode_A.png",
    "fig5_time_gap_B.png",
    "fig6_final_positions_A.png",
    "fig7_final_positions_B.png",
)


@stage_main(
    "paper",
    objective="success_mean",
    covers=cell_configs,
    results=TABLE_FILES,
    prestart=ProtocolRun,  # the pairs run while the MLflow run opens
)
def main(cfg: DictConfig, run: StageRun, out: Path, started: ProtocolRun) -> float:
    models: dict[tuple, LoggedControllers] = {}  # each pair's logged controller set
    nrmse = []
    pruning = trial_reporter()  # in an Optuna search with a pruner (docs/search.md)
    so_far: list[float] = []

    def log_cell(cell: dict, trained: list, fresh: bool) -> None:
        cell_cfg, pair = cell_of(run.cells, cell), (cell["env"], cell["sensors"])
        if fresh:  # each pair's set once, on the stage run, by the cell that trained it
            logged = run.log_controllers(cell_cfg, trained)
            if logged is not None:
                models[pair] = logged
            nrmse.extend(t.metrics for t in trained)
            # the pair's demonstrations and controllers, made here: the run's Dataset column
            run.log_made_inputs(cell_cfg, [models[pair]] if pair in models else [], False)
        text = describe("cell", cell_cfg) + f" Success {cell['left']:.0%} / {cell['right']:.0%}."
        with run.nested(cell_name(cell), cell_cfg, text) as child:
            child.log_made_inputs(cell_cfg, [models[pair]] if pair in models else [])
            child.log_results(
                {**cell_metrics(cell), **training_means([t.metrics for t in trained])}
            )
            child.log_table([cell], "tables/success.json")
            child.log_artifacts(out / cell_folder(cell))
        if pruning is not None:  # the mean success of the cells so far, cells in a fixed order
            so_far.append(float(cell["overall"]))
            pruning.report(sum(so_far) / len(so_far), len(so_far), len(so_far) == len(run.cells))

    cells = started.collect(log_cell, progress_enabled())
    for name in (*TABLE_FILES, *FIGURES):
        if (out / name).exists():
            run.log_artifacts(out / name)
    run.log_table(cells, "tables/success.json")
    headline = paper_metrics(cells, nrmse)
    run.log_metrics(headline)
    run.describe(
        f"{describe('paper', cfg, run.cells)} Mean success {headline['success_mean']:.0%} "
        f"(lowest entry {headline['success_min']:.0%})."
    )
    return headline["success_mean"]


if __name__ == "__main__":
    main()
