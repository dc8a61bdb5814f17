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
config. Other envs are longer (B 66, ``long`` 76): give ``gymnasium.make`` their
``max_episode_steps`` (``TMazeEnv.max_episode_steps``)."""


def register_gymnasium_env() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent; a no-op without gymnasium)."""
    try:
        import gymnasium
    except ImportError:  # e.g. a logged model's copy of this package in a lean environment
        return
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="tmaze.sim.gym_env:make_env",
            max_episode_steps=DEFAULT_EPISODE_STEPS,
        )


register_gymnasium_env()


#: Names of :mod:`tmaze.api` importable from the package itself (``from tmaze import compose``),
#: loaded on first use so that ``import tmaze`` stays cheap.
_API_NAMES = ("StageResult", "compose", "load_controller", "model_config", "run_stage")


def __getattr__(name: str):  # PEP 562: the library API, imported lazily
    if name in _API_NAMES:
        from tmaze import api

        return getattr(api, name)
    raise AttributeError(f"module 'tmaze' has no attribute {name!r}")
