"""The robot controller: a reservoirpy ``Model`` plus the scaling of its two outputs; and the
set of controllers one (env, sensors) pair trains, with the choice of one of them."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from reservoirpy import Model

from tmaze.errors import ConfigError, shown

BEST_BY = "nrmse_turn"
"""The training metric that names a set's best controller (lowest wins)."""
INDEX_PATTERN = re.compile(r"0|[1-9][0-9]{0,8}")
"""A controller's index in a set, as text (no sign, no leading zeros)."""


@dataclass
class Controller:
    """A trained (or to-be-trained) network that maps sensor readings to motor commands.

    The network is trained on commands divided by ``output_scale`` (turn/15, speed/17), so
    its outputs are of order 1; this class multiplies them back.  Commands are neither
    clipped nor checked: clipping to the actuator range is the simulator's job, and a
    diverging network must show up as non-finite commands, not as an exception.

    Parameters
    ----------
    model : reservoirpy.Model
        One sensor input, one output of dimension 2 (turn, speed) in scaled units [1].
    output_scale : np.ndarray, shape (2,)
        ``[max_turn_deg, max_speed]`` [deg, d.u.]; command = network output * output_scale.
    name : str, optional
        Used in log messages; defaults to ``model.name`` (set by
        :func:`tmaze.models.graph.build_model`) or ``"model"``.
    """

    model: Model
    output_scale: np.ndarray
    name: str | None = None

    def __post_init__(self) -> None:
        self.output_scale = np.asarray(self.output_scale, dtype=np.float64).reshape(-1)
        if self.output_scale.shape != (2,):
            raise ValueError(
                f"output_scale must have shape (2,) [deg, d.u.], got {self.output_scale.shape}"
            )
        if self.name is None:
            self.name = str(getattr(self.model, "name", "model"))

    @property
    def n_inputs(self) -> int:
        """[1] sensor inputs the model expects (``input_dim`` of its ``Input`` node).

        Raises ``ValueError`` before the model has been initialised (trained or stepped).
        """
        node = self.model.inputs[0]
        if node.input_dim is None:
            raise ValueError(f"model {self.name} is not initialised; its input size is unknown")
        return int(node.input_dim)

    def reset(self) -> None:
        """Zero every node state and delay buffer (the paper's x(0) = 0 of each episode)."""
        if self.model.initialized:
            self.model.reset()

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance the network by one timestep.

        Parameters
        ----------
        u : np.ndarray, shape (n_inputs,)
            Sensor readings [1] (distances and hues in [0, 1], plus noise).

        Returns
        -------
        np.ndarray, shape (2,)
            ``[turn [deg], speed [d.u.]]`` for this step; unclipped, may be non-finite.
        """
        out = self.model.step(np.asarray(u, dtype=np.float64))
        return np.asarray(out, dtype=np.float64) * self.output_scale

    def run(self, u: np.ndarray) -> np.ndarray:
        """Run one episode open-loop from a zero state (resets first).

        Parameters
        ----------
        u : np.ndarray, shape (T, n_inputs)
            Sensor readings [1] for T timesteps.

        Returns
        -------
        np.ndarray, shape (T, 2)
            ``[turn [deg], speed [d.u.]]`` per step; unclipped, may be non-finite.
        """
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2:
            raise ValueError(f"u must have shape (T, n_inputs), got {u.shape}")
        self.reset()
        out = self.model.run(u)
        return np.asarray(out, dtype=np.float64).reshape(len(u), -1) * self.output_scale


def best_index(values: Sequence[float]) -> int:
    """Index of the lowest of ``values`` (the first on a tie; NaN never wins), e.g. the
    training ``nrmse_turn`` of each controller of a set."""
    if len(values) == 0:
        raise ValueError("best_index needs at least one value")
    return min(range(len(values)), key=lambda i: (math.isnan(values[i]), values[i], i))


def reservoir_index(choice: Any, n: int, best: int | None, key: str = "reservoir") -> int:
    """The controller a ``choice`` names in a set of ``n``: an index ``0..n-1``, or ``None``
    / ``"best"`` for the set's ``best`` (None when it records no training metrics).

    Raises
    ------
    tmaze.errors.ConfigError
        ``<key>: got ...; allowed: ...``: an index out of range, something else than an int
        or ``best``, or ``best`` of a set that cannot name one.
    """
    allowed = f"best or a reservoir index 0..{n - 1} (the set holds {n})"
    if choice is None or choice == "best":
        if best is None:
            raise ConfigError(
                key,
                f"got {shown(choice)}, but these {n} controllers record no training "
                f"{BEST_BY} to choose the best by",
                f"a reservoir index 0..{n - 1}",
            )
        return best
    if isinstance(choice, str) and INDEX_PATTERN.fullmatch(choice):
        choice = int(choice)
    if not isinstance(choice, (int, np.integer)) or isinstance(choice, bool) or not 0 <= choice < n:
        raise ConfigError(key, f"got {shown(choice)}", allowed)
    return int(choice)


@dataclass(frozen=True)
class ControllerSet:
    """The controllers of one product, with their training record.

    Attributes
    ----------
    controllers : list of Controller
        In the saved order: controller ``i`` is reservoir ``i``.
    training : list of dict or None
        Each controller's training metrics (``nrmse_turn``, ...) from the manifest, checked;
        None when the product records none.
    """

    controllers: list[Controller]
    training: list[dict[str, float]] | None = None

    @property
    def best(self) -> int | None:
        """The controller with the lowest training ``nrmse_turn`` (the only one of a set of
        one); None when the product records no training metrics to choose by."""
        if self.training is not None:
            return best_index([float(r[BEST_BY]) for r in self.training])
        return 0 if len(self.controllers) == 1 else None

    def select(self, reservoir: Any = None, key: str = "reservoir") -> int:
        """The index ``reservoir`` names (:func:`reservoir_index`; default the best)."""
        return reservoir_index(reservoir, len(self.controllers), self.best, key)
