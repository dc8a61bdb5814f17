"""What the server steps: sessions, each one robot's reservoir state under one controller.

The server only needs the small :class:`SessionEngine` interface: open a session for a
controller (state x = 0), reset it, close it, and advance any subset of open sessions by one
step from their sensor vectors. Each session's commands must equal, bit for bit (float64),
what reservoirpy's ``Model.step`` gives that robot on its own, whatever else is stepped with
it — so a robot driven through the server behaves exactly as in process.

:class:`ReferenceSessions` meets that by construction: one reservoirpy ``Model`` per
controller, and each session's node states and delay buffers are put into the model around
its own ``Model.step`` call. :class:`BatchedSessions` keeps every session's state in the
batched engine's session pool and steps all the sessions of a call at once.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from tmaze.models.controller import Controller

log = logging.getLogger(__name__)


class SessionEngine(Protocol):
    """Stateful controllers for many independent robots.

    Session handles are ints chosen by the engine; a closed handle is never stepped again.
    """

    name: str
    n_controllers: int
    n_inputs: int

    def open(self, controller: int) -> int:
        """A new session driven by controller index ``controller``, state x = 0."""
        ...

    def reset(self, session: int) -> None:
        """Zero the session's state (a new episode, same controller)."""
        ...

    def close(self, session: int) -> None:
        """Forget the session and free its state."""
        ...

    def step(self, sessions: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance ``sessions`` (k,) by one step on sensor vectors ``u`` (k, n_inputs);
        return their commands (k, 2) float64, ``[turn [deg], speed [d.u.]]``, unclipped."""
        ...


class ReferenceSessions:
    """Every session steps through its controller's own reservoirpy ``Model.step``.

    Parameters
    ----------
    controllers : sequence of Controller
        Trained controllers (e.g. from :func:`tmaze.models.store.load_controllers`), all
        reading the same number of inputs; their order defines the controller indices.

    Notes
    -----
    A session's state is what reservoirpy keeps between steps: every node's ``state`` and
    the model's ``feedback_buffers`` (delayed edges). Before a session's step they are put
    into the shared model, after it they are read back; ``Model.step`` replaces them rather
    than writing into them, and each session starts from its own copy of the zero state, so
    sessions never share an array. Cost: one ``Model.step`` per session and step (≈ 40 µs
    for a 500-unit ESN).
    """

    name = "reference"

    def __init__(self, controllers: Sequence[Controller]) -> None:
        if not controllers:
            raise ValueError("a session engine needs at least one controller")
        widths = {c.n_inputs for c in controllers}
        if len(widths) != 1:
            raise ValueError(f"controllers read different input sizes {sorted(widths)}")
        self.controllers = list(controllers)
        self.n_controllers = len(self.controllers)
        self.n_inputs = widths.pop()
        self._zero = [self._zero_state(c) for c in self.controllers]
        self._sessions: dict[int, tuple[int, Any]] = {}
        self._handles = itertools.count()

    @staticmethod
    def _zero_state(controller: Controller) -> tuple[list, dict]:
        controller.reset()
        model = controller.model
        return [node.state for node in model.nodes], model.feedback_buffers

    def _fresh(self, controller: int) -> tuple[list, dict]:
        """A private copy of the zero state (arrays copied; nodes and edges shared)."""
        states, buffers = self._zero[controller]
        return (
            [{key: np.copy(value) for key, value in s.items()} for s in states],
            {edge: np.copy(buffer) for edge, buffer in buffers.items()},
        )

    def open(self, controller: int) -> int:
        if not 0 <= controller < self.n_controllers:
            raise IndexError(f"controller {controller}; this engine has {self.n_controllers}")
        handle = next(self._handles)
        self._sessions[handle] = (controller, self._fresh(controller))
        return handle

    def reset(self, session: int) -> None:
        controller, _ = self._sessions[session]
        self._sessions[session] = (controller, self._fresh(controller))

    def close(self, session: int) -> None:
        del self._sessions[session]

    def __len__(self) -> int:
        return len(self._sessions)

    def step(self, sessions: np.ndarray, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        out = np.empty((len(sessions), 2))
        for row, handle in enumerate(np.asarray(sessions).tolist()):
            controller, (states, buffers) = self._sessions[handle]
            c = self.controllers[controller]
            model = c.model
            for node, state in zip(model.nodes, states, strict=True):
                node.state = state
            model.feedback_buffers = buffers
            out[row] = c.step(u[row])
            saved = ([node.state for node in model.nodes], model.feedback_buffers)
            self._sessions[handle] = (controller, saved)
        return out


class BatchedSessions:
    """Sessions in the batched engine's :class:`~tmaze.models.batched.SessionPool`: every
    session stepped together is one vectorised step (one block-diagonal sparse product per
    reservoir), float64.

    Only the sparse layout (reservoirpy's default scipy-sparse ``W`` / ``Win``) sums each
    robot's terms in reservoirpy's order, so only it is accepted: see :func:`make_engine`.
    """

    name = "batched"

    def __init__(self, controllers: Sequence[Controller]) -> None:
        from tmaze.models.batched import UnsupportedGraph, compile_sessions

        self._pool = compile_sessions(controllers, dtype=np.float64)
        if self._pool.layout != "sparse":
            raise UnsupportedGraph(
                str(controllers[0].name),
                "*",
                f"{self._pool.layout} weights agree with Model.step to rounding only",
            )
        self.n_controllers = self._pool.n_controllers
        self.n_inputs = self._pool.n_inputs

    def open(self, controller: int) -> int:
        return self._pool.open(int(controller))

    def reset(self, session: int) -> None:
        self._pool.reset(session)

    def close(self, session: int) -> None:
        self._pool.close(session)

    def __len__(self) -> int:
        return len(self._pool)

    def step(self, sessions: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._pool.step(sessions, u)


ENGINES = ("batched", "reference")
"""Values of ``serve.engine``."""


def make_engine(controllers: Sequence[Controller], kind: str) -> SessionEngine:
    """The session engine ``kind`` (one of :data:`ENGINES`) over ``controllers``.

    ``batched`` falls back to ``reference`` (with one log line) for a graph it cannot step
    exactly, as the closed-loop evaluator does; the engine's ``name`` says which one runs.
    """
    if kind == "batched":
        from tmaze.models.batched import UnsupportedGraph

        try:
            return BatchedSessions(controllers)
        except UnsupportedGraph as err:
            log.warning("%s", err)
            return ReferenceSessions(controllers)
    if kind == "reference":
        return ReferenceSessions(controllers)
    raise ValueError(f"serve.engine: got {kind!r}; allowed: {', '.join(ENGINES)}")
