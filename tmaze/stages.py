"""The work of each pipeline stage, as plain functions of a composed config.

``pipelines/<stage>.py`` only wires Hydra and MLflow around these; tests and notebooks can call
them directly. Each writes its outputs into ``out`` and returns the metrics it measured.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from tmaze.app import CONF_DIR
from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig, to_object, validate
from tmaze.demonstrator import Demonstrations, collect_demonstrations
from tmaze.evaluate import EpisodeResults
from tmaze.models.controller import Controller
from tmaze.protocol import (
    TrainedController,
    cell_summary,
    evaluate_controllers,
    train_controllers,
    training_key,
)
from tmaze.report import (
    difficulty_markdown,
    plot_episode,
    plot_final_positions,
    plot_trajectories,
    table_markdown,
)
from tmaze.sim.geometry import MazeGeometry


def demonstrate(cfg: DictConfig, out: Path, progress: bool = True) -> dict[str, float]:
    """Collect ``demonstrator.n_demos`` expert episodes; write ``demos.npz``, ``summary.json``
    and two figures (all trajectories; one episode's traces in the paper's Fig. 4 layout).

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
    demos.save(out / "demos.npz", config=np.array(OmegaConf.to_yaml(cfg, resolve=True)))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_demo_figures(geometry, robot, env, demos, out)
    return summary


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


def save_controllers(controllers: list[Controller], path: Path) -> Path:
    """Pickle trained controllers (reservoirpy nodes pickle with their weights)."""
    path.write_bytes(pickle.dumps(list(controllers)))
    return path


def load_controllers(path: Path) -> list[Controller]:
    """Inverse of :func:`save_controllers` (a single pickled Controller is accepted too);
    only load files this project wrote."""
    loaded = pickle.loads(Path(path).read_bytes())
    return loaded if isinstance(loaded, list) else [loaded]


def train(
    cfg: DictConfig, demos: Demonstrations | None, out: Path, progress: bool = True
) -> tuple[list[TrainedController], dict[str, float]]:
    """Train the ``protocol.reservoirs`` controllers of the config's (env, sensors) pair, the
    first on ``demos`` (if given); write ``controllers.pkl`` and ``metrics.json``.

    Returns
    -------
    trained : list of TrainedController
    metrics : dict
        Mean over controllers of ``nrmse_turn``, ``nrmse_speed`` (training NRMSE per output).
    """
    trained = train_controllers(cfg, progress=progress, first_demos=demos)
    metrics = {
        key: float(np.mean([t.metrics[key] for t in trained]))
        for key in ("nrmse_turn", "nrmse_speed")
    }
    out.mkdir(parents=True, exist_ok=True)
    save_controllers([t.controller for t in trained], out / "controllers.pkl")
    per_controller = [t.metrics for t in trained]
    (out / "metrics.json").write_text(
        json.dumps({"mean": metrics, "controllers": per_controller}, indent=2)
    )
    return trained, metrics


def evaluate(
    cfg: DictConfig, controllers: list[Controller], out: Path, progress: bool = True
) -> tuple[dict, EpisodeResults]:
    """Closed-loop test of ``controllers`` in the config's cell; write ``tables.json``,
    ``episodes.npz`` and the figures (an episode in Fig. 4 layout, final positions).
    """
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    results = evaluate_controllers(cfg, controllers, progress=progress)
    cell = cell_summary(env.name, robot.n_sensors, cfg.evaluator.sensor_noise, results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.json").write_text(json.dumps({"cells": [cell]}, indent=2))
    save_episodes(results, out / "episodes.npz")
    geometry = MazeGeometry.from_config(env)
    tag = cell_name(cell)
    plot_episode_of(geometry, robot, results, 0, out / "episode.png", f"{tag}: episode 0")
    plot_final_positions(
        geometry,
        results.trajectory[:, -1, :2],
        results.sign_side,
        out / "final_positions.png",
        f"{tag}: final positions of {len(results.outcome)} runs",
    )
    return cell, results


def save_episodes(results: EpisodeResults, path: Path) -> Path:
    """Write every array of ``results`` (plus the derived cue/turn steps) to ``.npz``."""
    arrays = {k: v for k, v in vars(results).items() if isinstance(v, np.ndarray)}
    np.savez_compressed(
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
            ("cue lost", results.cue_lost[j]),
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


def cell_configs(cfg: DictConfig, overrides: list[str]) -> list[DictConfig]:
    """One composed config per (env, sensors, noise) cell.

    The cells are ``protocol.envs × protocol.sensors × protocol.noises``, except that an
    explicit ``env=…``, ``robot=…`` / ``robot.n_sensors=…`` or ``evaluator.sensor_noise=…``
    override pins that axis to the chosen value — so ``-m env=A,B robot=sensors3,sensors7``
    sweeps run one cell per job. Each cell is the stage's primary config composed with the
    user's other overrides (a model, demonstrator or ``env.*`` change applies to every cell).
    Needs an initialised Hydra (inside a stage, or a test's ``initialize_config_dir``).
    """
    from hydra import compose

    def key(override: str) -> str:
        return override.lstrip("+~").split("=")[0]

    chosen = {key(o) for o in overrides}
    envs = [cfg.env.name] if "env" in chosen else list(cfg.protocol.envs)
    pinned_robot = chosen & {"robot", "robot.n_sensors"}
    sensors = [cfg.robot.n_sensors] if pinned_robot else list(cfg.protocol.sensors)
    pinned_noise = "evaluator.sensor_noise" in chosen
    noises = [cfg.evaluator.sensor_noise] if pinned_noise else list(cfg.protocol.noises)
    cell_axes = {"env", "robot", "evaluator.sensor_noise"}
    kept = [o for o in overrides if key(o) not in cell_axes and not key(o).startswith("hydra")]
    configs = []
    for env_name in envs:
        for n in sensors:
            robot = [f"robot=sensors{n}"]
            if not (CONF_DIR / "robot" / f"sensors{n}.yaml").exists():
                robot = ["robot=sensors7", f"robot.n_sensors={n}"]
            for noise in noises:
                cell = [*kept, f"env={env_name}", *robot, f"evaluator.sensor_noise={noise}"]
                composed = compose(config_name=str(cfg.stage), overrides=cell)
                validate(composed)
                configs.append(composed)
    return configs


def write_paper_outputs(
    cells: list[dict],
    results: dict[str, EpisodeResults],
    demos: dict[str, Demonstrations],
    cfgs: dict[str, DictConfig],
    out: Path,
) -> list[Path]:
    """``tables.json``, ``tables.md`` and the paper's Figs. 4–7 for a finished protocol.

    Parameters
    ----------
    cells : list of dict
        :func:`tmaze.protocol.cell_summary` of every cell.
    results, demos, cfgs : dict keyed by :func:`cell_name`
        Episodes, the first controller's demonstrations and the composed config of each cell.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "tables.json", out / "tables.md"]
    written[0].write_text(json.dumps({"cells": cells}, indent=2))
    noises = sorted({c["noise"] for c in cells})
    numbers = {0.01: "I", 0.05: "II"}
    md = [table_markdown(cells, s, numbers.get(round(s, 4), f"({s:g})")) for s in noises]
    md.append(difficulty_markdown(cells))
    written[1].write_text("\n\n".join(md) + "\n")
    for name, res in results.items():
        save_episodes(res, out / f"episodes_{name.replace(' ', '_')}.npz")

    def pick(env: str) -> str | None:
        # the paper's figures show 7 sensors at 1 % noise; fall back to the richest cell
        mine = [c for c in cells if c["env"] == env]
        if not mine:
            return None
        best = max(mine, key=lambda c: (c["sensors"] == 7, -c["noise"], c["sensors"]))
        return cell_name(best)

    figure_of = {"A": ("fig4_episode_A.png", "fig6_final_positions_A.png")}
    figure_of["B"] = ("fig5_time_gap_B.png", "fig7_final_positions_B.png")
    for env, (episode_png, final_png) in figure_of.items():
        name = pick(env)
        if name is None:
            continue
        res, c = results[name], cfgs[name]
        geometry = MazeGeometry.from_config(to_object(c.env, EnvConfig))
        robot = to_object(c.robot, RobotConfig)
        ok = np.flatnonzero(res.success & (res.sign_side == 0))
        j = int(ok[0]) if ok.size else 0
        gap = res.turn_start[j] - res.cue_lost[j]
        title = f"{name}: run {j}" + (f", time gap {gap:.0f} steps" if np.isfinite(gap) else "")
        written.append(
            plot_episode_of(
                geometry, robot, res, j, out / episode_png, title, demos.get(name), env == "B"
            )
        )
        written.append(
            plot_final_positions(
                geometry,
                res.trajectory[:, -1, :2],
                res.sign_side,
                out / final_png,
                f"{name}: final positions of {len(res.outcome)} runs (* left goal, o right goal)",
            )
        )
    return written


# Config keys that determine a stage's product: a train run looks for the demonstrate run
# whose dataset hash matches its own, an evaluate run for the matching controller.
DATASET_KEYS = ("seed", "env", "robot", "demonstrator")
CONTROLLER_KEYS = (*DATASET_KEYS, "model", "trainer")
PRODUCT_TAGS = {"demonstrate": ("tmaze.dataset_hash", DATASET_KEYS)}
PRODUCT_TAGS["train"] = ("tmaze.controller_hash", CONTROLLER_KEYS)


def product_tags(cfg: DictConfig, stage: str) -> dict[str, str]:
    """The tag by which later stages find this stage's product (empty for other stages)."""
    from tmaze import tracking

    if stage not in PRODUCT_TAGS:
        return {}
    tag, keys = PRODUCT_TAGS[stage]
    return {tag: tracking.config_hash(cfg, keys=keys)}


def upstream_artifact(cfg: DictConfig, spec: str | None, stage: str, rel_path: str) -> Path | None:
    """Locate the artifact ``rel_path`` a previous ``stage`` produced for this config.

    Parameters
    ----------
    spec : str or None
        A local file path, an MLflow run id, or None for the latest finished ``stage`` run
        whose product hash matches ``cfg``.

    Returns
    -------
    Path or None
        None when ``spec`` is None and no matching run exists (or tracking is off).
    """
    from tmaze import tracking

    if spec is not None and Path(str(spec)).exists():
        return Path(str(spec))
    if spec is not None:
        return tracking.download_artifact(str(spec), rel_path)
    if not cfg.tracking.enabled:
        return None
    run_id = tracking.find_latest_finished(stage, tags=product_tags(cfg, stage))
    return None if run_id is None else tracking.download_artifact(run_id, rel_path)


def run_protocol(
    cfg: DictConfig,
    overrides: list[str],
    out: Path,
    on_cell: Callable[[dict, list[TrainedController], bool], None] | None = None,
    progress: bool = True,
) -> list[dict]:
    """The ``paper`` stage: every cell of ``cfg.protocol``, then tables and figures.

    Parameters
    ----------
    overrides : list of str
        The user's Hydra overrides, applied to every cell (see :func:`cell_configs`).
    on_cell : callable, optional
        Called after each cell with its summary, its controllers and whether they were
        trained for this cell (False when an earlier noise level trained them).

    Returns
    -------
    list of dict
        :func:`tmaze.protocol.cell_summary` of every cell.
    """
    trained: dict[tuple, list[TrainedController]] = {}
    cells, results, demos, cfgs = [], {}, {}, {}
    for cell_cfg in tqdm(cell_configs(cfg, overrides), desc="cells", disable=not progress):
        pair = (str(cell_cfg.env.name), int(cell_cfg.robot.n_sensors))
        fresh = pair not in trained
        if fresh:  # both noise levels test the same controllers
            trained[pair] = train_controllers(cell_cfg, progress=progress)
        controllers = [t.controller for t in trained[pair]]
        res = evaluate_controllers(cell_cfg, controllers, progress=progress)
        cell = cell_summary(*pair, cell_cfg.evaluator.sensor_noise, res)
        cell["demos"] = demos_summary(cell_cfg, trained[pair])
        if on_cell is not None:
            on_cell(cell, trained[pair], fresh)
        name = cell_name(cell)
        cells.append(cell)
        results[name], demos[name], cfgs[name] = res, trained[pair][0].demos, cell_cfg
    write_paper_outputs(cells, results, demos, cfgs, out)
    return cells


def demos_summary(cfg: DictConfig, trained: list[TrainedController]) -> dict[str, float]:
    """:meth:`Demonstrations.summary` of every controller's training data pooled: how long the
    expert's runs are and how hard its world is (the cell's ``demos`` entry)."""
    env = to_object(cfg.env, EnvConfig)
    pooled = Demonstrations.concat([t.demos for t in trained])
    return pooled.summary(MazeGeometry.from_config(env), env.warmup_steps)


def mean_success(cells: list[dict]) -> float:
    """Mean of the table entries (left and right of every cell): the sweep objective."""
    return sum(c["left"] + c["right"] for c in cells) / (2 * len(cells))
