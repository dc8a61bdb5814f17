"""tmaze: reservoir-computing robot control on the road sign problem (Antonelo et al., 2008).

Importing the package registers the gymnasium environment :data:`ENV_ID` by name only: the
simulator is imported when ``gymnasium.make(ENV_ID, ...)`` builds one
(:func:`tmaze.sim.gym_env.make_env`).
"""

ENV_ID = "tmaze/TMaze-v0"
"""The gymnasium id of the single-robot T-maze (:class:`tmaze.sim.gym_env.TMazeEnv`)."""

DEFAULT_EPISODE_STEPS = 58
"""[steps] the registration's ``max_episode_steps``: the episode length (``env.warmup_steps +
env.horizon``, 20 + 38) of the env ``gymnasium.make(ENV_ID)`` builds by default (env A), so
its ``TimeLimit`` ends the episode exactly where the env does. A test checks it against the
config."""

ENV_IDS: dict[str, tuple[str, int]] = {
    ENV_ID: ("A", DEFAULT_EPISODE_STEPS),
    "tmaze/TMaze-B-v0": ("B", 66),
    "tmaze/TMaze-long-v0": ("long", 79),  # 20 + 59: its horizon follows corridor_scale 3
}
"""Every registered id → (``env_name`` it builds, its ``max_episode_steps`` [steps]). One id per
env, as gymnasium registers variants, so each ``TimeLimit`` ends where that env does (a
registration holds one limit; ``TMaze-v0`` with ``env_name="B"`` would cut B at A's 58 steps).
A test checks each length against its env's config."""


def register_gymnasium_env() -> None:
    """Register every id of :data:`ENV_IDS` with gymnasium (idempotent; a no-op without it)."""
    try:
        import gymnasium
    except ImportError:  # e.g. a logged model's copy of this package in a lean environment
        return
    for env_id, (env_name, steps) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="tmaze.sim.gym_env:make_env",
                kwargs={"env_name": env_name},
                max_episode_steps=steps,
            )


register_gymnasium_env()


#: Names of :mod:`tmaze.api` importable from the package itself (``from tmaze import compose``),
#: loaded on first use so that ``import tmaze`` stays cheap.
_API_NAMES = ("StageResult", "compose", "load_controller", "model_config", "run_stage")


def __getattr__(name: str):  # PEP 562: the library API, imported lazily
    if name in _API_NAMES:
        # by name, not an import statement: a logged model carries the modules its loader
        # imports (tmaze.tracking.models.project_code follows import statements), and the
        # API (stages, simulator) is no part of it
        import importlib

        return getattr(importlib.import_module("tmaze.api"), name)
    raise AttributeError(f"module 'tmaze' has no attribute {name!r}")
