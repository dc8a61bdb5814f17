"""The delay study (docs/delay.md): the horizon that follows the corridor, and the pure parts
of ``experiments.delay_study`` (selection on validation episodes only, intervals, errors)."""

from __future__ import annotations

import math

import pytest

from tests.conftest import compose_config
from tmaze.config import ConfigError, corridor_horizon, validate


@pytest.mark.parametrize(
    ("scale", "horizon"), [(1, 38), (2, 49), (3, 59), (5, 80), (7, 100), (10, 131)]
)
def test_long_horizon_follows_the_corridor(scale: int, horizon: int) -> None:
    cfg = compose_config("paper", ["env=long", f"env.corridor_scale={scale}"])
    validate(cfg)
    assert cfg.env.horizon == horizon
    # the rule: A's 38 steps plus the extra corridor at cruise speed, with 20 % slack
    assert horizon == math.ceil(38 + 1.2 * 146 * (scale - 1) / 17)


def test_an_explicit_horizon_wins_and_a_and_b_keep_the_papers() -> None:
    assert compose_config("paper", ["env=long", "env.horizon=80"]).env.horizon == 80
    assert compose_config("paper", ["env=A"]).env.horizon == 38
    assert compose_config("paper", ["env=B"]).env.horizon == 46


def test_a_shrunk_corridor_is_one_line() -> None:
    with pytest.raises(ConfigError) as err:
        validate(compose_config("paper", ["env=long", "env.corridor_scale=0.5"]))
    text = str(err.value)
    assert "\n" not in text and "env.corridor_scale" in text
    with pytest.raises(ConfigError, match="slack"):
        corridor_horizon(38, 2.0, 146.0, 17.0, 0.5)
