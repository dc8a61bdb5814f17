"""Write the example frames of the gymnasium env (docs/figures/gym_env_frames_B.png).

The scripted expert (privileged pose and sign side, the demonstrator of the pipeline) drives
one episode of ``tmaze/TMaze-v0`` with ``render_mode="rgb_array"``; the figure puts side by
side the frame of the first step a sensor reads the sign and the frame of the last step::

    python -m experiments.gym_frame                             # env B, sensors7, seed 0
    python -m experiments.gym_frame --env A --out x.png env.corridor_scale=1.5  # + overrides
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

DEFAULT_OUT = Path("docs/figures/gym_env_frames_B.png")


def expert_frames(
    env_name: str = "B",
    robot_name: str = "sensors7",
    overrides: Sequence[str] = (),
    seed: int = 0,
    sign_side: int = 1,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Frames of one expert episode: the first step a sensor reads the sign, and the last.

    Parameters
    ----------
    env_name, robot_name : str
        Files of ``conf/env`` and ``conf/robot``.
    overrides : sequence of str
        Further Hydra overrides of the ``demonstrate`` stage config (env, demonstrator).
    seed : int
        ``env.reset(seed=...)``.
    sign_side : int
        0 left, 1 right.

    Returns
    -------
    sign_frame, last_frame : ndarray of uint8, shape (H, W, 3)
    info : dict
        The last step's info (``outcome``, ``is_success``, ...).
    """
    import gymnasium

    from tmaze import ENV_ID
    from tmaze.app import compose_config
    from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig, to_object
    from tmaze.demonstrator import ScriptedExpert

    cfg = compose_config("demonstrate", [f"env={env_name}", f"robot={robot_name}", *overrides])
    env_cfg, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    env = gymnasium.make(
        ENV_ID,
        env_name=env_name,
        robot_name=robot_name,
        overrides=list(overrides),
        render_mode="rgb_array",
        # this env's own episode length, not the registration's (env A's)
        max_episode_steps=env_cfg.warmup_steps + env_cfg.horizon,
    )
    sim = env.unwrapped.sim
    expert = ScriptedExpert(sim.geometry, robot, to_object(cfg.demonstrator, DemonstratorConfig))
    obs, info = env.reset(seed=seed, options={"sign_side": sign_side})
    expert.reset(np.array([sign_side]))
    sign_frame = None
    done = False
    while not done:
        if sim.moving:
            expert.perceive(sim.poses, obs[None])
        command = expert.act(sim.poses)[0] if sim.moving else np.zeros(2)
        obs, _, terminated, truncated, info = env.step(command)
        if sign_frame is None and info["sees_sign"].any():
            sign_frame = env.render()
        done = terminated or truncated
    if sign_frame is None:
        raise RuntimeError(f"no sensor read the sign in this episode ({env_cfg.name}, seed {seed})")
    return sign_frame, env.render(), info


def side_by_side(frames: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    """Frames of one height side by side, ``gap`` px of white between them."""
    spacer = np.full((frames[0].shape[0], gap, 3), 255, dtype=np.uint8)
    parts: list[np.ndarray] = []
    for k, frame in enumerate(frames):
        parts.extend([spacer, frame] if k else [frame])
    return np.concatenate(parts, axis=1)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="PNG to write")
    parser.add_argument("--env", default="B", help="a file of conf/env")
    parser.add_argument("--robot", default="sensors7", help="a file of conf/robot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sign-side", type=int, choices=(0, 1), default=1)
    parser.add_argument("overrides", nargs="*", help="further Hydra overrides (env.horizon=...)")
    args = parser.parse_args(argv)
    import matplotlib.image

    sign_frame, last_frame, info = expert_frames(
        args.env, args.robot, args.overrides, args.seed, args.sign_side
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(args.out, side_by_side([sign_frame, last_frame]))
    print(f"{args.out}: outcome {info['outcome']}, success {info['is_success']}")


if __name__ == "__main__":
    main()
