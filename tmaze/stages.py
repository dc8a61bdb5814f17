"""The work of each pipeline stage, as plain functions of a composed config.

``pipelines/<stage>.py`` only wires Hydra and MLflow around these; tests and notebooks can call
them directly. Each writes its outputs into ``out`` and returns the metrics it measured.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig, to_object
from tmaze.demonstrator import Demonstrations, collect_demonstrations
from tmaze.report import plot_episode, plot_trajectories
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
    demos = collect_demonstrations(
        env, robot, demo_cfg, cfg.seed, key=("demonstrate",), progress=progress
    )
    geometry = MazeGeometry.from_config(env)
    summary = demos.summary(geometry)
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
