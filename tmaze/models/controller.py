"""The robot controller: a reservoirpy ``Model`` plus the scaling of its two outputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from reservoirpy import Model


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
