"""Shared fixtures: the real configs from ``conf/``, composed by Hydra as the stages do.

Tests use the shipped YAML files rather than hand-written copies, so a changed dimension in
``conf/`` is tested as it will run; shrink or tweak them with ``dataclasses.replace``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pytest
from omegaconf import DictConfig

from tmaze.config import EnvConfig, RobotConfig
from tmaze.sim.geometry import MazeGeometry

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


@pytest.fixture(scope="session", autouse=True)
def launch_id() -> None:
    """The launch id the stages' output folders end in (``tmaze.app.LAUNCH_ENV``): a stage
    exports it before Hydra composes; tests that compose the Hydra node themselves need it."""
    import os

    from tmaze.app import LAUNCH_ENV, launch_id

    os.environ.setdefault(LAUNCH_ENV, launch_id())


@pytest.fixture(scope="session", autouse=True)
def user_cache(tmp_path_factory) -> None:
    """Caches that default to the user's (``$XDG_CACHE_HOME/tmaze``, e.g. the spectrum cache
    of an untracked stage) go to a session folder: tests write nothing outside their tmp."""
    import os

    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))


def compose_config(stage: str = "demonstrate", overrides: Sequence[str] = ()) -> DictConfig:
    """Compose ``conf/<stage>.yaml`` with Hydra overrides (:func:`tmaze.app.compose_config`)."""
    from tmaze.app import compose_config as compose

    return compose(stage, overrides)


def load_env(name: str) -> EnvConfig:
    """``conf/env/<name>.yaml`` as an :class:`EnvConfig`."""
    from tmaze.config import to_object

    return to_object(compose_config(overrides=[f"env={name}"]).env, EnvConfig)


def load_robot(name: str) -> RobotConfig:
    """``conf/robot/<name>.yaml`` as a :class:`RobotConfig`."""
    from tmaze.config import to_object

    return to_object(compose_config(overrides=[f"robot={name}"]).robot, RobotConfig)


@pytest.fixture(scope="session")
def env_a() -> EnvConfig:
    return load_env("A")


@pytest.fixture(scope="session")
def env_b() -> EnvConfig:
    return load_env("B")


@pytest.fixture(scope="session")
def robot3() -> RobotConfig:
    return load_robot("sensors3")


@pytest.fixture(scope="session")
def robot7() -> RobotConfig:
    return load_robot("sensors7")


@pytest.fixture(scope="session")
def geometry_a(env_a: EnvConfig) -> MazeGeometry:
    return MazeGeometry.from_config(env_a)


@pytest.fixture(scope="session")
def geometry_b(env_b: EnvConfig) -> MazeGeometry:
    return MazeGeometry.from_config(env_b)
