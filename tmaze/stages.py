"""The work of each pipeline stage, as plain functions of a composed config.

``pipelines/<stage>.py`` only wires Hydra and MLflow around these; tests and notebooks can call
them directly. Each writes its outputs into ``out`` and returns the metrics it measured.
"""

from __future__ import annotations

import copy
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from tmaze.app import CONF_DIR, compose_config
from tmaze.config import (
    ConfigError,
    DemonstratorConfig,
    EnvConfig,
    RobotConfig,
    to_object,
    validate,
)
from tmaze.demonstrator import Demonstrations, collect_demonstrations
from tmaze.difficulty import CUE_GROUPS, cue_group
from tmaze.evaluate import EpisodeResults
from tmaze.machine import cpu_kind
from tmaze.models.controller import Controller
from tmaze.models.graph import user_allowlist
from tmaze.models.store import load_controllers, save_controllers
from tmaze.parallel import TaskPool, available_workers
from tmaze.products import MANIFEST, ProductError, read_manifest, write_manifest
from tmaze.protocol import (
    TrainedController,
    cell_summary,
    evaluate_controllers,
    train_controllers,
    training_key,
)
from tmaze.report import (
    cue_split_markdown,
    difficulty_markdown,
    plot_episode,
    plot_final_positions,
    plot_trajectories,
    table_latex,
    table_markdown,
    table_number,
    wilson_interval,
    write_table_csv,
)
from tmaze.sim.geometry import MazeGeometry
from tmaze.tracking.provenance import CONTROLLERS, DEMOS, user_code_metadata


def demonstrate(cfg: DictConfig, out: Path, progress: bool = True) -> dict[str, float]:
    """Collect ``demonstrator.n_demos`` expert episodes; write the dataset product ``demos/``
    (``demos.npz`` + checksummed manifest), ``summary.json`` and two figures (all
    trajectories; one episode's traces in the paper's Fig. 4 layout).

    Returns
    -------
    dict
        ``steps_mean``, ``steps_sd`` [steps], ``success_rate``, ``n_demos``, ``collision_rate``.
    """
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    demo_cfg = to_object(cfg.demonstrator, DemonstratorConfig)
    # reservoir 0's stream: the train stage fed with this dataset trains what the paper
    # stage trains
    key = training_key(env, robot, 0)
    demos = collect_demonstrations(env, robot, demo_cfg, cfg.seed, key=key, progress=progress)
    geometry = MazeGeometry.from_config(env)
    summary = demos.summary(geometry, env.warmup_steps)
    out.mkdir(parents=True, exist_ok=True)
    save_dataset(demos, cfg, out / DATASET_DIR)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_demo_figures(geometry, robot, env, demos, out)
    return summary


DATASET_DIR = DEMOS.name
"""Folder of the demonstrate stage's product (and its MLflow artifact path)."""
DATASET_FILE = "demos.npz"
DATASET_KIND, DATASET_FORMAT = "demonstrations", "tmaze.demonstrations/1"
CONTROLLERS_DIR = CONTROLLERS.name
"""Folder of the train stage's product (and its MLflow artifact path)."""


def save_dataset(demos: Demonstrations, cfg: DictConfig, directory: Path) -> str:
    """Write ``demos`` as a dataset product: ``demos.npz`` (with the composed config inside)
    and a checksummed ``manifest.json``; return the manifest's sha256."""
    directory.mkdir(parents=True, exist_ok=True)
    demos.save(directory / DATASET_FILE, config=np.array(OmegaConf.to_yaml(cfg, resolve=True)))
    meta = {
        "n_demos": int(demos.sign_side.shape[0]),
        "n_inputs": int(demos.inputs.shape[2]),
        "steps": int(demos.inputs.shape[1]),
        "env": str(cfg.env.name),
        "sensors": int(cfg.robot.n_sensors),
        "seed": int(cfg.seed),
    }
    return write_manifest(directory, DATASET_KIND, DATASET_FORMAT, [DATASET_FILE], meta)


def load_dataset(path: Path, expected_sha256: str | None = None) -> Demonstrations:
    """Read a dataset product (its folder, or the ``demos.npz`` inside it) after verifying
    its checksums; :class:`~tmaze.products.ProductError` if anything does not match."""
    path = Path(path)
    directory = path if path.is_dir() else path.parent
    manifest = read_manifest(directory, DATASET_KIND, (DATASET_FORMAT,), expected_sha256)
    demos = Demonstrations.load(directory / DATASET_FILE)
    got = {
        "n_demos": demos.inputs.shape[0],
        "steps": demos.inputs.shape[1],
        "n_inputs": demos.inputs.shape[2],
    }
    for key, value in got.items():
        if manifest["metadata"].get(key) != value:
            raise ProductError(
                f"{directory / MANIFEST}: metadata {key} is "
                f"{manifest['metadata'].get(key)!r}; {DATASET_FILE} holds {value}"
            )
    return demos


def check_dataset_fits(demos: Demonstrations, cfg: DictConfig, source: str) -> None:
    """Refuse a dataset recorded with another sensor count or episode length than ``cfg``."""
    robot = to_object(cfg.robot, RobotConfig)
    env = to_object(cfg.env, EnvConfig)
    steps = env.warmup_steps + env.horizon
    _, got_steps, got_inputs = demos.inputs.shape
    if got_inputs != robot.n_inputs or got_steps != steps:
        raise ProductError(
            f"{source}: dataset has {got_inputs} inputs x {got_steps} steps; this config needs "
            f"{robot.n_inputs} inputs ({robot.n_sensors} sensors) x {steps} steps"
        )


def load_demos_input(
    path: Path, expected_sha256: str | None, cfg: DictConfig, source: str
) -> Demonstrations:
    """The ``demos`` a stage consumes: checksums verified, then fitted to ``cfg``.

    The loader :func:`tmaze.app.stage_main` calls before any run starts, so a truncated,
    swapped or mismatched dataset is one line of error, never a training run.
    """
    demos = load_dataset(path, expected_sha256)
    check_dataset_fits(demos, cfg, source)
    return demos


def load_controllers_input(
    path: Path, expected_sha256: str | None, cfg: DictConfig, source: str
) -> list[Controller]:
    """The ``controllers`` a stage consumes: checksums verified, rebuilt, fitted to ``cfg``.

    Node classes outside reservoirpy's come only from the user's ``model.allowed_modules``
    (this run's config and command line), never from the product's own ``model.yaml``."""
    controllers = load_controllers(path, expected_sha256, allowed_modules=user_allowlist(cfg))
    check_controllers_fit(controllers, cfg, source)
    return controllers


def write_demo_figures(
    geometry: MazeGeometry, robot: RobotConfig, env: EnvConfig, demos: Demonstrations, out: Path
) -> list[Path]:
    """Maze with every demonstration path, and the first episode's sensor/actuator traces."""
    paths = np.concatenate([demos.poses, demos.final_poses[:, None]], axis=1)
    return [
        plot_trajectories(
            geometry,
            paths[:, env.warmup_steps :],
            demos.sign_side,
            out / "demos_trajectories.png",
            f"env {env.name}: {len(demos.sign_side)} demonstrations, {robot.n_sensors} sensors",
        ),
        plot_episode(
            geometry,
            robot.n_sensors,
            env.warmup_steps,
            demos.inputs[0],
            demos.targets[0],
            paths[0],
            int(demos.sign_side[0]),
            out / "demo_episode.png",
            f"env {env.name}: demonstration 0 (sign {'left' if demos.sign_side[0] == 0 else 'right'})",
            label="demonstrator",
        ),
    ]


def check_controllers_fit(controllers: list[Controller], cfg: DictConfig, source: str) -> None:
    """Refuse controllers that read another sensor count than ``cfg``'s robot, or that are
    fewer than ``protocol.reservoirs`` (a cell tests exactly that many)."""
    robot = to_object(cfg.robot, RobotConfig)
    wrong = {c.n_inputs for c in controllers} - {robot.n_inputs}
    if wrong:
        raise ProductError(
            f"{source}: controllers read {sorted(wrong)} inputs; this config's robot gives "
            f"{robot.n_inputs} ({robot.n_sensors} sensors)"
        )
    if len(controllers) != int(cfg.protocol.reservoirs):
        raise ProductError(
            f"{source}: {len(controllers)} controllers; protocol.reservoirs is "
            f"{cfg.protocol.reservoirs}"
        )


@dataclass
class RemoteControllers:
    """The ``evaluate`` stage's server connection, opened before its MLflow run
    (:func:`connect_remote`); ``server`` and ``controllers`` are None unless
    ``evaluator.engine=remote``."""

    server: Any = None  # tmaze.serve.client.Client
    controllers: list | None = None

    def cancel(self) -> None:
        """Close the connection (the server frees its sessions); idempotent."""
        if self.server is not None:
            self.server.close()


def connect_remote(
    cfg: DictConfig, overrides: list[str], out: Path, cells: list[DictConfig] | None = None
) -> RemoteControllers:
    """The ``evaluate`` stage's prestart: with ``evaluator.engine=remote``, connect to the
    server and check its controllers against the config before any run or folder exists,
    so an endpoint where no server answers is one config error (exit 2), like a
    ``tracking.uri`` where no MLflow server answers, and controllers that do not fit are an
    input error."""
    if cfg.evaluator.engine != "remote":
        return RemoteControllers()
    from tmaze.serve.client import ServerGone, connect

    try:
        server = connect(cfg.evaluator.endpoint)
    except ServerGone as err:
        raise ConfigError(
            "evaluator.endpoint",
            f"got {cfg.evaluator.endpoint!r}: {err}",
            "tcp://host:port of a running `python -m pipelines.serve` (engine=remote)",
        ) from None
    started = RemoteControllers(server)
    try:
        started.controllers = server.controllers()
        check_controllers_fit(started.controllers, cfg, f"{server.endpoint} ({server.source})")
    except BaseException:
        started.cancel()
        raise
    return started


def train(
    cfg: DictConfig, demos: Demonstrations | None, out: Path, progress: bool = True
) -> tuple[list[TrainedController], dict[str, float]]:
    """Train the ``protocol.reservoirs`` controllers of the config's (env, sensors) pair, the
    first on ``demos`` (if given); write the controllers product ``controllers/`` (weights as
    arrays + the graph config, checksummed; :mod:`tmaze.models.store`) and ``metrics.json``.

    Returns
    -------
    trained : list of TrainedController
    metrics : dict
        Mean over controllers of ``nrmse_turn``, ``nrmse_speed`` (training NRMSE per output).
    """
    trained = train_controllers(cfg, progress=progress, first_demos=demos)
    metrics = training_means([t.metrics for t in trained])
    out.mkdir(parents=True, exist_ok=True)
    per_controller = [t.metrics for t in trained]
    save_controllers(
        [t.controller for t in trained],
        cfg.model,
        out / CONTROLLERS_DIR,
        {
            "env": str(cfg.env.name),
            "sensors": int(cfg.robot.n_sensors),
            "seed": int(cfg.seed),
            "training": per_controller,
            **user_code_metadata(cfg),  # the code of the model's own nodes, if any
        },
    )
    (out / "metrics.json").write_text(
        json.dumps({"mean": metrics, "controllers": per_controller}, indent=2)
    )
    return trained, metrics


def evaluate(
    cfg: DictConfig, controllers: list[Controller], out: Path, progress: bool = True
) -> tuple[dict, EpisodeResults]:
    """Closed-loop test of ``controllers`` in the config's cell; write its outputs
    (:func:`write_cell_outputs`) into ``out``."""
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    results = evaluate_controllers(cfg, controllers, progress=progress)
    cell = cell_summary(env.name, robot.n_sensors, cfg.evaluator.sensor_noise, results)
    write_cell_outputs(cell, results, cfg, out)
    return cell, results


TABLE_FILES = ("tables.json", "tables.md", "tables.csv", "tables.tex")
"""What :func:`write_tables` writes (a stage's result files: logged, and copied from a reused
run)."""

CELL_OUTPUTS = (*TABLE_FILES, "episodes.npz", "episode.png", "final_positions.png")
"""What :func:`write_cell_outputs` writes: an evaluate run's artifacts; a paper cell run's
are the same but ``episode.png`` (the paper stage draws Figs. 4-5 instead)."""


def write_cell_outputs(
    cell: dict, results: EpisodeResults, cfg: DictConfig, out: Path, episode_figure: bool = True
) -> Path:
    """One cell's outputs: :data:`TABLE_FILES` (the cell), ``episodes.npz`` and
    the figures: final positions of every run and, if ``episode_figure``, episode 0 in the
    Fig. 4 layout (the paper stage's cells leave it out: Figs. 4-5 show its chosen episodes,
    and eight more trace figures would cost seconds).

    Returns
    -------
    Path
        ``out``.
    """
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    out.mkdir(parents=True, exist_ok=True)
    write_tables([cell], out)
    save_episodes(results, out / "episodes.npz")
    geometry = MazeGeometry.from_config(env)
    tag = cell_name(cell)
    if episode_figure:
        plot_episode_of(geometry, robot, results, 0, out / "episode.png", f"{tag}: episode 0")
    plot_cell_final_positions(cell, results, geometry, out / "final_positions.png")
    return out


def plot_cell_final_positions(
    cell: dict, results: EpisodeResults, geometry: MazeGeometry, path: Path
) -> Path:
    """The final positions of every run of ``cell`` (the paper's Figs. 6-7) at ``path``."""
    return plot_final_positions(
        geometry,
        results.trajectory[:, -1, :2],
        results.sign_side,
        path,
        f"{cell_name(cell)}: final positions of {len(results.outcome)} runs",
    )


def write_tables(cells: list[dict], out: Path) -> list[Path]:
    """The tables of ``cells``, each file from the same numbers (:mod:`tmaze.report`):

    - ``tables.json``: ``measured_on`` (the CPU kind of this process,
      :func:`tmaze.machine.cpu_kind`: entries are exact on one kind, README
      "Reproducibility") and ``cells`` (every cell's summary);
    - ``tables.md``: the paper's table per noise level, the success split by how the cue was
      received, then how hard each cell's world was;
    - ``tables.csv``: one row per table entry (:func:`tmaze.report.table_entries`);
    - ``tables.tex``: the paper's Tables I and II as booktabs tables.
    """
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in TABLE_FILES]
    paths[0].write_text(json.dumps({"measured_on": cpu_kind(), "cells": cells}, indent=2))
    noises = sorted({c["noise"] for c in cells})
    md = [table_markdown(cells, s, table_number(s)) for s in noises]
    md.append(cue_split_markdown(cells))
    md.append(difficulty_markdown(cells))
    paths[1].write_text("\n\n".join(md) + "\n")
    write_table_csv(cells, paths[2])
    tex = [
        "% The paper's Tables I and II (tmaze.report.table_latex); needs \\usepackage{booktabs}",
        *(f"% Table {table_number(s)}\n{table_latex(cells, s, table_number(s))}" for s in noises),
    ]
    paths[3].write_text("\n\n".join(tex) + "\n")
    return paths


def save_episodes(results: EpisodeResults, path: Path) -> Path:
    """Write every array of ``results`` (plus the derived cue/turn steps) to ``.npz``.

    Uncompressed: deflate saves ~14 % of a cell's 2.7 MB (float poses and readings) at
    ~35x the time (0.1 s a cell).
    """
    arrays = {k: v for k, v in vars(results).items() if isinstance(v, np.ndarray)}
    np.savez(
        path,
        **arrays,
        warmup=np.array(results.warmup),
        cue_lost=results.cue_lost,
        turn_start=results.turn_start,
        success=results.success,
    )
    return path


def cell_name(cell: dict) -> str:
    """Short human name of a table cell, e.g. ``A sensors7 noise0.01``."""
    return f"{cell['env']} sensors{cell['sensors']} noise{cell['noise']:g}"


def cell_folder(cell: dict) -> str:
    """Folder of a paper cell's outputs, e.g. ``cells/A_sensors7_noise0.01``."""
    return "cells/" + cell_name(cell).replace(" ", "_")


def cell_of(configs: list[DictConfig], cell: dict) -> DictConfig:
    """The composed config of ``cell`` among a run's cell ``configs``."""
    key = (cell["env"], cell["sensors"], cell["noise"])
    for c in configs:
        if (str(c.env.name), int(c.robot.n_sensors), float(c.evaluator.sensor_noise)) == key:
            return c
    raise KeyError(f"no config of cell {cell_name(cell)}")


def plot_episode_of(
    geometry: MazeGeometry,
    robot: RobotConfig,
    results: EpisodeResults,
    j: int,
    path: Path,
    title: str,
    demos: Demonstrations | None = None,
    marks: bool = False,
) -> Path:
    """Episode ``j`` of ``results`` in the Fig. 4 layout (with a demonstration of the same
    goal side dashed, if ``demos`` is given; cue-lost / turn-start circled if ``marks``)."""
    side = int(results.sign_side[j])
    ref_cmd = ref_traj = None
    if demos is not None:
        d = int(np.flatnonzero(demos.sign_side == side)[0])
        ref_cmd = demos.targets[d]
        ref_traj = np.concatenate([demos.poses[d], demos.final_poses[d][None]])
    named = {}
    if marks:
        for name, step in (
            ("sign last seen", results.cue_lost[j]),
            ("turn starts", results.turn_start[j]),
        ):
            if np.isfinite(step) and step >= 0:
                named[name] = int(step)
    return plot_episode(
        geometry,
        robot.n_sensors,
        results.warmup,
        results.inputs[j],
        results.outputs[j],
        results.trajectory[j],
        side,
        path,
        title,
        reference_commands=ref_cmd,
        reference_trajectory=ref_traj,
        marks=named,
    )


@dataclass(frozen=True)
class PairPlan:
    """One (env, sensors) pair of a protocol run: what to compose and which noise cells.

    Attributes
    ----------
    env : str
    sensors : int
    stage : str
        The primary config (``paper``).
    overrides : tuple of str
        The user's overrides that apply to every cell, plus this pair's env and robot.
    noises : tuple of float
        The test sensor noise of each of its cells.
    """

    env: str
    sensors: int
    stage: str
    overrides: tuple[str, ...]
    noises: tuple[float, ...]

    def cells(self) -> list[tuple[str, int, float]]:
        """(env, sensors, noise) of each cell."""
        return [(self.env, self.sensors, n) for n in self.noises]


def protocol_plan(cfg: DictConfig, overrides: list[str]) -> list[PairPlan]:
    """The (env, sensors) pairs and noise cells a protocol run covers (nothing composed).

    The cells are ``protocol.envs × protocol.sensors × protocol.noises``, except that an
    explicit ``env=…``, ``robot=…`` / ``robot.n_sensors=…`` or ``evaluator.sensor_noise=…``
    override pins that axis to the chosen value — so ``-m env=A,B robot=sensors3,sensors7``
    sweeps run one cell per job. Each cell is the stage's primary config composed with the
    user's other overrides (a model, demonstrator or ``env.*`` change applies to every cell).
    """

    def key(override: str) -> str:
        return override.lstrip("+~").split("=")[0]

    chosen = {key(o) for o in overrides}
    envs = [cfg.env.name] if "env" in chosen else list(cfg.protocol.envs)
    pinned_robot = chosen & {"robot", "robot.n_sensors"}
    sensors = [cfg.robot.n_sensors] if pinned_robot else list(cfg.protocol.sensors)
    pinned_noise = "evaluator.sensor_noise" in chosen
    noises = [cfg.evaluator.sensor_noise] if pinned_noise else list(cfg.protocol.noises)
    cell_axes = {"env", "robot", "evaluator.sensor_noise"}
    # hydra.* overrides belong to the launch, except the search path the cells compose from
    kept = [
        o
        for o in overrides
        if key(o) not in cell_axes
        and (not key(o).startswith("hydra") or key(o) == "hydra.searchpath")
    ]
    plans = []
    for env_name in envs:
        for n in sensors:
            robot = [f"robot=sensors{n}"]
            if not (CONF_DIR / "robot" / f"sensors{n}.yaml").exists():
                robot = ["robot=sensors7", f"robot.n_sensors={n}"]
            plans.append(
                PairPlan(
                    str(env_name),
                    int(n),
                    str(cfg.stage),
                    (*kept, f"env={env_name}", *robot),
                    tuple(float(s) for s in noises),
                )
            )
    return plans


def compose_pair(plan: PairPlan) -> list[DictConfig]:
    """The validated config of each of a pair's cells.

    Composed once: the noise cells differ in one value only, set as a command-line override
    sets it (over any config file), so each equals composing its own full override list.
    """
    pair = compose_config(plan.stage, plan.overrides)
    configs = []
    for noise in plan.noises:
        composed = copy.deepcopy(pair)
        composed.evaluator.sensor_noise = noise
        validate(composed)
        configs.append(composed)
    return configs


def cell_configs(cfg: DictConfig, overrides: list[str]) -> list[DictConfig]:
    """One composed config per (env, sensors, noise) cell of :func:`protocol_plan`, in its
    order (pair by pair, noise by noise)."""
    return [c for plan in protocol_plan(cfg, overrides) for c in compose_pair(plan)]


FIGURES = {
    "A": ("fig4_episode_A.png", "fig6_final_positions_A.png"),
    "B": ("fig5_time_gap_B.png", "fig7_final_positions_B.png"),
}
"""The paper's Figs. 4-7: an episode and the final positions of every run, per env."""


def figure_cells(cells: list[tuple[str, int, float]]) -> dict[tuple[str, int, float], str]:
    """Which cell each env's figures show: the paper's (7 sensors at the lowest noise),
    else the richest cell of that env.

    Parameters
    ----------
    cells : list of (env, sensors, noise)

    Returns
    -------
    dict
        (env, sensors, noise) of the chosen cell -> its env (a key of :data:`FIGURES`).
    """
    chosen = {}
    for env in FIGURES:
        mine = [c for c in cells if c[0] == env]
        if mine:
            chosen[max(mine, key=lambda c: (c[1] == 7, -c[2], c[1]))] = env
    return chosen


def write_paper_figures(
    cell: dict,
    results: EpisodeResults,
    demos: Demonstrations,
    cfg: DictConfig,
    out: Path,
    env: str,
    final_positions: Path | None = None,
) -> list[Path]:
    """The paper's figures of ``env`` (:data:`FIGURES`) from the cell that shows them
    (:func:`figure_cells`): a successful left run in the Fig. 4 layout — one that saw the
    sign only while driving, where there is one — with the last sight of the sign and the
    turn start circled, and the final positions of every run.

    ``demos`` are the first controller's demonstrations (the dashed reference of Fig. 4).
    ``final_positions`` is the cell's own final-positions figure (:func:`write_cell_outputs`),
    if it is drawn already: it is the same figure, copied rather than drawn again.
    """
    name = cell_name(cell)
    written = []
    episode_png, final_png = FIGURES[env]
    geometry = MazeGeometry.from_config(to_object(cfg.env, EnvConfig))
    robot = to_object(cfg.robot, RobotConfig)
    left_ok = results.success & (results.sign_side == 0)
    driving = cue_group(results.sees_sign, results.warmup) == CUE_GROUPS.index("driving")
    ok = np.flatnonzero(left_ok & driving)
    ok = ok if ok.size else np.flatnonzero(left_ok)
    j = int(ok[0]) if ok.size else 0
    gap = results.turn_start[j] - results.cue_lost[j]
    title = f"{name}: run {j}" + (f", time gap {gap:.0f} steps" if np.isfinite(gap) else "")
    written.append(
        plot_episode_of(geometry, robot, results, j, out / episode_png, title, demos, True)
    )
    if final_positions is not None:
        written.append(Path(shutil.copyfile(final_positions, out / final_png)))
    else:
        written.append(plot_cell_final_positions(cell, results, geometry, out / final_png))
    return written


@dataclass
class PairOutcome:
    """What one (env, sensors) pair of the protocol gives back: its controllers and the
    summary of each of its cells (every cell's outputs are already written)."""

    trained: list[TrainedController]
    cells: list[dict]


def run_pair(
    cfgs: list[DictConfig] | PairPlan, out: Path, figures: dict[float, str]
) -> PairOutcome:
    """One (env, sensors) pair: its cells' configs (composed here from a :class:`PairPlan`
    if not given), its controllers trained once and tested in each cell; every cell's
    outputs (:func:`write_cell_outputs`, in ``out / cell_folder(cell)``) and the paper
    figures of the cells in ``figures`` (noise -> the env of :data:`FIGURES` they show)."""
    cfgs = compose_pair(cfgs) if isinstance(cfgs, PairPlan) else cfgs
    trained = train_controllers(cfgs[0], progress=False)
    controllers = [t.controller for t in trained]
    cells = []
    for cell_cfg in cfgs:
        res = evaluate_controllers(cell_cfg, controllers, progress=False)
        noise = float(cell_cfg.evaluator.sensor_noise)
        cell = cell_summary(str(cell_cfg.env.name), int(cell_cfg.robot.n_sensors), noise, res)
        cell["demos"] = demos_summary(cell_cfg, trained)
        cell_out = write_cell_outputs(
            cell, res, cell_cfg, out / cell_folder(cell), episode_figure=False
        )
        if noise in figures:
            write_paper_figures(
                cell,
                res,
                trained[0].demos,
                cell_cfg,
                out,
                figures[noise],
                final_positions=cell_out / "final_positions.png",
            )
        cells.append(cell)
    return PairOutcome(trained, cells)


PENDING = ".pending"
"""Where the pairs' workers write (one folder per pair) until their outputs are adopted."""


class ProtocolRun:
    """The ``paper`` stage's pairs, started in worker processes: :meth:`collect` takes their
    results (and writes the tables), :meth:`cancel` stops them and removes what they wrote.

    Starting is cheap and early: the stage starts its pairs before it opens its MLflow run
    (importing MLflow and opening the store take seconds), and cancels them if the store
    fails or holds a finished run to reuse. Each pair writes into its own folder under
    ``out / PENDING``; a finished pair's outputs move into ``out`` before anyone sees them,
    so a cancelled run leaves nothing behind.

    Parameters
    ----------
    cfg, overrides, out, configs
        As in :func:`run_protocol`.
    """

    def __init__(
        self,
        cfg: DictConfig,
        overrides: list[str],
        out: Path,
        configs: list[DictConfig] | None = None,
    ) -> None:
        self.out = out
        self.plans = protocol_plan(cfg, overrides)
        shown = figure_cells([c for p in self.plans for c in p.cells()])
        # the 7-sensor pairs cast more rays and draw the figures: start them first
        self.order = sorted(range(len(self.plans)), key=lambda i: -self.plans[i].sensors)
        given: dict[tuple[str, int], list[DictConfig]] = {}
        for c in configs or []:
            given.setdefault((str(c.env.name), int(c.robot.n_sensors)), []).append(c)
        out.mkdir(parents=True, exist_ok=True)
        self.pending = out / PENDING
        tasks = []
        for t, i in enumerate(self.order):
            plan = self.plans[i]
            pair_cfgs = given.get((plan.env, plan.sensors), plan)
            figures = {c[2]: shown[c] for c in plan.cells() if c in shown}
            tasks.append((pair_cfgs, self.pending / str(t), figures))
        workers = available_workers(int(cfg.protocol.workers), len(tasks))
        names = [f"{self.plans[i].env} sensors{self.plans[i].sensors}" for i in self.order]
        self._pool = TaskPool(run_pair, tasks, workers, names)

    def collect(
        self,
        on_cell: Callable[[dict, list[TrainedController], bool], None] | None = None,
        progress: bool = True,
    ) -> list[dict]:
        """Every pair's cells, as :func:`run_protocol` returns them (``on_cell`` as there)."""
        done: dict[int, PairOutcome] = {}
        reported = 0  # on_cell sees the pairs in the order they start: the first ones finish
        # first, so their logging overlaps the others' work
        total = sum(len(p.noises) for p in self.plans)
        try:
            with tqdm(total=total, desc="cells", disable=not progress) as bar:
                for t, outcome in self._pool.results():
                    _adopt(self.pending / str(t), self.out)
                    done[t] = outcome
                    bar.update(len(outcome.cells))
                    while reported in done:
                        finished = done[reported]
                        for j, cell in enumerate(finished.cells):
                            if on_cell is not None:
                                on_cell(cell, finished.trained, j == 0)
                        finished.trained = []  # logged: the parent need not keep the models
                        reported += 1
        finally:
            self.cancel()
        order = self.order
        cells = [
            cell for t in sorted(range(len(order)), key=order.__getitem__) for cell in done[t].cells
        ]
        write_tables(cells, self.out)
        return cells

    def cancel(self) -> None:
        """Stop the workers and remove what they have not handed over; idempotent."""
        self._pool.cancel()
        shutil.rmtree(self.pending, ignore_errors=True)


def _adopt(source: Path, out: Path) -> None:
    """Move a finished pair's outputs from its folder ``source`` into ``out`` (folders that
    several pairs fill, like ``cells/``, entry by entry)."""
    if not source.exists():
        return
    for entry in sorted(source.iterdir()):
        target = out / entry.name
        if entry.is_dir() and target.is_dir():
            _adopt(entry, target)
        else:
            entry.replace(target)
    source.rmdir()


def run_protocol(
    cfg: DictConfig,
    overrides: list[str],
    out: Path,
    on_cell: Callable[[dict, list[TrainedController], bool], None] | None = None,
    progress: bool = True,
    configs: list[DictConfig] | None = None,
) -> list[dict]:
    """The ``paper`` stage: every cell of ``cfg.protocol``, then tables and figures.

    The (env, sensors) pairs run in ``protocol.workers`` processes (0: one per core); each
    composes its cells, trains its controllers once and tests them at every noise level.
    Results do not depend on the number of workers. (:class:`ProtocolRun` started and
    collected at once.)

    Parameters
    ----------
    overrides : list of str
        The user's Hydra overrides, applied to every cell (see :func:`protocol_plan`).
    on_cell : callable, optional
        Called in this process for each cell with its summary, its controllers and whether
        they were trained for this cell (False for the pair's later noise levels, which
        test the same controllers); pair by pair in the order they start (7-sensor pairs
        first), each pair's cells by noise. The cell's outputs (:func:`write_cell_outputs`)
        are in ``out / cell_folder(cell)`` by then.
    configs : list of DictConfig, optional
        The cell configs, if the caller composed them already (``cell_configs(cfg,
        overrides)``, in its order); else each worker composes its pair's.

    Returns
    -------
    list of dict
        :func:`tmaze.protocol.cell_summary` of every cell, in the order of
        :func:`cell_configs`.
    """
    return ProtocolRun(cfg, overrides, out, configs).collect(on_cell, progress)


def demos_summary(cfg: DictConfig, trained: list[TrainedController]) -> dict[str, float]:
    """:meth:`Demonstrations.summary` of every controller's training data pooled: how long the
    expert's runs are and how hard its world is (the cell's ``demos`` entry).

    The counts say what they count: ``demos_per_reservoir`` (each controller's own dataset,
    ``demonstrator.n_demos``) and ``demos_total`` (all of them, the episodes the statistics
    pool: reservoirs x per reservoir).
    """
    env = to_object(cfg.env, EnvConfig)
    pooled = Demonstrations.concat([t.demos for t in trained])
    stats = pooled.summary(MazeGeometry.from_config(env), env.warmup_steps)
    per = {int(t.demos.sign_side.shape[0]) for t in trained}
    if len(per) != 1:  # one config trains every controller of a cell: never two counts
        raise ValueError(f"controllers trained on {sorted(per)} demonstrations each")
    counts = {"demos_per_reservoir": per.pop(), "demos_total": stats.pop("n_demos")}
    return {**counts, **stats}


def mean_success(cells: list[dict]) -> float:
    """Mean of the table entries (left and right of every cell): the sweep objective."""
    return sum(c["left"] + c["right"] for c in cells) / (2 * len(cells))


def paper_metrics(cells: list[dict], nrmse: list[dict[str, float]]) -> dict[str, float]:
    """The headline metrics of a paper run (each cell's own are on its cell run).

    Parameters
    ----------
    cells : list of dict
        Every cell's summary.
    nrmse : list of dict
        The training metrics of every controller.

    Returns
    -------
    dict
        ``success_mean`` / ``success_min`` (over the table entries, left and right of every
        cell), ``success_mean_ci_low`` / ``success_mean_ci_high`` (95 % Wilson interval of
        the episodes pooled: ``success_mean`` itself when every entry has as many episodes),
        ``neither_mean`` (runs ending in no arm), ``nrmse_turn``, ``nrmse_speed`` (training
        NRMSE, mean over controllers).
    """
    entries = [c[side] for c in cells for side in ("left", "right")]
    # successes per entry back from its fraction: n * (k / n) is k up to rounding
    counts = [(c[side], c[f"n_{side}"]) for c in cells for side in ("left", "right")]
    k = sum(round(p * n) for p, n in counts if n)
    n = sum(n for _, n in counts)
    low, high = wilson_interval(int(k), int(n))
    out = {
        "success_mean": mean_success(cells),
        "success_mean_ci_low": low,
        "success_mean_ci_high": high,
        "success_min": float(min(entries)),
        "neither_mean": float(np.mean([c["neither"] for c in cells])),
    }
    return {**out, **training_means(nrmse)}


def training_means(metrics: list[dict[str, float]]) -> dict[str, float]:
    """Each training metric (``nrmse_turn``, ``nrmse_speed``, ``n_samples``), mean over the
    given controllers: a run's value of the metric its controllers' models carry."""
    return {k: float(np.mean([m[k] for m in metrics])) for k in metrics[0]} if metrics else {}


def describe(stage: str, cfg: DictConfig, cells: list[DictConfig] | None = None) -> str:
    """One sentence on what a stage run does (its MLflow description, before the result)."""
    env, n = cfg.env.name, cfg.robot.n_sensors
    if stage == "demonstrate":
        return f"demonstrate: {cfg.demonstrator.n_demos} expert episodes, env {env}, {n} sensors, seed {cfg.seed}."
    per_cell = f"{cfg.protocol.reservoirs} controllers ({cfg.model.get('name')})"
    if stage == "train":
        return f"train: {per_cell}, env {env}, {n} sensors, seed {cfg.seed}."
    runs = f"{cfg.protocol.reservoirs} controllers ({cfg.model.get('name')}) x {cfg.protocol.runs_per_reservoir} runs"
    if stage in ("evaluate", "cell"):
        return f"{stage}: env {env}, {n} sensors, test noise {cfg.evaluator.sensor_noise:g}; {runs}, seed {cfg.seed}."
    if stage == "paper" and cells:
        names = ", ".join(
            dict.fromkeys(
                f"{c.env.name}{c.robot.n_sensors}@{c.evaluator.sensor_noise:g}" for c in cells
            )
        )
        return f"paper: {len(cells)} cells ({names}); {runs} each, seed {cfg.seed}."
    return f"{stage}: seed {cfg.seed}."


#: [bytes] the most of a result file a stage prints (a paper run's tables.md is ~6 kB).
MAX_RESULT_BYTES = 1 << 16


def result_text(stage: str, out: Path) -> str:
    """What a stage prints when it ends: its result, read from its output folder.

    The files may be a reused run's, copied from the store: read as data from a stranger,
    at most :data:`MAX_RESULT_BYTES`, and one that does not read is named in one line."""
    names = {"paper": "tables.md", "evaluate": "tables.md"}
    name = names.get(stage, {"demonstrate": "summary.json", "train": "metrics.json"}.get(stage))
    path = out / name if name else None
    if path is None or not path.is_file():
        return ""
    try:
        with open(path, "rb") as handle:
            text = handle.read(MAX_RESULT_BYTES + 1).decode("utf-8")
        if len(text.encode()) > MAX_RESULT_BYTES:
            raise ValueError(f"larger than {MAX_RESULT_BYTES} bytes")
        if name == "tables.md":
            return text.strip()
        data = json.loads(text)
        if stage == "demonstrate":
            return (
                f"demonstrations: {data['n_demos']} episodes, success "
                f"{data['success_rate']:.0%}, steps to goal {data['steps_mean']:.1f} ± "
                f"{data['steps_sd']:.1f}, collided before the goal "
                f"{data['difficulty.collision_before_goal_rate']:.0%}, sign in view during "
                f"the warm-up {data['difficulty.cue_warmup_rate']:.0%}"
            )
        return (
            f"trained {len(data['controllers'])} controllers: training NRMSE turn "
            f"{data['mean']['nrmse_turn']:.3f}, speed {data['mean']['nrmse_speed']:.3f} "
            f"(mean over controllers)"
        )
    except (OSError, ValueError, KeyError, TypeError, IndexError, RecursionError) as err:
        problem = " ".join(str(err).split())[:120] or type(err).__name__
        return f"{name}: not readable as a {stage} result ({type(err).__name__}: {problem})"
