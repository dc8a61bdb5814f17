"""Robot side of the controller server: connect, open sessions, step them.

One robot::

    from tmaze.serve import connect

    with connect("tcp://127.0.0.1:5757") as server:     # token: $TMAZE_SERVE_TOKEN, if set
        robot = server.open(controller=0)                # a session, reservoir state x = 0
        while driving:
            turn_deg, speed = robot.step(sensors)        # one round trip per control step
        robot.reset()                                    # next episode: x = 0 again

Many robots, one message per control step::

    policy = server.policy()
    policy.reset([0, 0, 1, 1])                           # controller of each robot
    commands = policy.step(sensors)                      # (4, n_inputs) -> (4, 2)

Errors: :class:`RemoteError` when the server refuses a request (the connection and every
session stay usable); :class:`ServerGone` when the server cannot be reached, closes the
connection, or sends no reply within ``timeout`` seconds — never a hang.
"""

from __future__ import annotations

import itertools
import os
import select
import selectors
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tmaze.serve import wire
from tmaze.serve.wire import ErrorCode, Message, MessageType, ServerInfo, WireError

TOKEN_ENV = "TMAZE_SERVE_TOKEN"
"""Environment variable a client takes its token from when none is passed (the server's
default ``serve.token_env``)."""

DEFAULT_TIMEOUT_S = 30.0
DEFAULT_BUSY_POLL_S = 0.001  # [s] poll 1 ms for a reply before sleeping (see Client)
RECV_BYTES = 1 << 16  # [bytes] read per recv call


class ServerGone(ConnectionError):
    """The server is unreachable, closed the connection, or did not reply in time.

    The client is closed afterwards; its sessions are gone with the connection.
    """


class RemoteError(RuntimeError):
    """The server refused one request; the connection and its sessions go on.

    Attributes
    ----------
    code : ErrorCode or int
        Why (``ErrorCode.NOT_FINITE``, ``ErrorCode.BAD_WIDTH``, ...).
    index : int or None
        The offending item of the request (e.g. the robot whose vector held a NaN).
    """

    def __init__(self, code: int, index: int, message: str) -> None:
        try:
            self.code: ErrorCode | int = ErrorCode(code)
            name = self.code.name
        except ValueError:  # a code newer than this client
            self.code, name = code, f"error {code}"
        self.index = None if index == wire.NO_INDEX else index
        self._args = (code, index, message)
        super().__init__(f"{name}: {message}")

    def __reduce__(self) -> tuple:  # picklable with its fields, like every tmaze error
        return type(self), self._args


class Client:
    """One connection to a controller server (protocol :mod:`tmaze.serve.wire`).

    Parameters
    ----------
    endpoint : str
        ``tcp://host:port`` (or ``host:port``).
    token : str, optional
        Sent in the HELLO; default the environment variable :data:`TOKEN_ENV` (if set).
    timeout : float
        [s] longest wait for the connection and for any reply before :class:`ServerGone`.
    busy_poll_s : float
        [s] how long to poll for a reply before sleeping (default 1 ms; 0: sleep at once).
        Polling saves the ~0.3 ms a sleeping CPU of a quiet machine takes to wake, but only on
        a core nothing else wants: where other processes compete, a polling client is runnable rather than
        asleep, so the kernel does not wake it when the reply arrives and it waits for the
        next scheduler tick (up to 4 ms at 250 Hz) instead (docs/serve.md).

    Attributes
    ----------
    info : ServerInfo
        What the server announced: ``n_controllers``, ``n_inputs``, limits, ``details``
        (controllers source and sha256, engine).
    """

    def __init__(
        self,
        endpoint: str,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        busy_poll_s: float = DEFAULT_BUSY_POLL_S,
    ) -> None:
        self._sock: socket.socket | None = None
        self._readable: selectors.BaseSelector | None = None
        self._policy: RemotePolicy | None = None
        host, port = wire.parse_endpoint(endpoint)
        self.endpoint = wire.format_endpoint(host, port)
        self.timeout = float(timeout)
        self.busy_poll_s = float(busy_poll_s)
        self._ids = itertools.count(1)
        self._inbox = bytearray()
        try:
            self._sock = socket.create_connection((host, port), timeout=self.timeout)
        except OSError as err:
            raise ServerGone(f"cannot connect to {self.endpoint}: {_reason(err)}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # non-blocking: waits are a bounded spin, then a selector with the timeout
        self._sock.setblocking(False)
        self._readable = selectors.DefaultSelector()
        self._readable.register(self._sock, selectors.EVENT_READ)
        if token is None:
            token = os.environ.get(TOKEN_ENV, "")
        msg = self._call(MessageType.HELLO, 0, token.encode())
        self.info = ServerInfo.read(msg)

    # --- plumbing ------------------------------------------------------------------------

    def _gone(self, why: str) -> ServerGone:
        self.close()
        return ServerGone(f"controller server {self.endpoint} {why}")

    def _wait(self, deadline: float, writing: bool = False) -> None:
        """Sleep until the socket is readable (writable), or :class:`ServerGone` at
        ``deadline`` (``time.monotonic()``)."""
        assert self._sock is not None
        remaining = deadline - time.monotonic()
        if writing:
            ready = remaining > 0 and select.select([], [self._sock], [], remaining)[1]
        else:
            assert self._readable is not None
            ready = remaining > 0 and self._readable.select(remaining)
        if not ready:
            what = "accepted no data" if writing else "sent no reply"
            raise self._gone(f"{what} within {self.timeout:g} s")

    def _send_all(self, data: bytes) -> None:
        assert self._sock is not None
        view, deadline = memoryview(data), time.monotonic() + self.timeout
        while view:
            try:
                view = view[self._sock.send(view) :]
            except BlockingIOError:
                self._wait(deadline, writing=True)
            except OSError as err:
                raise self._gone(f"dropped the connection ({_reason(err)})") from None

    def _recv_frame(self) -> bytes:
        """The next reply message (without its length prefix). Polls for ``busy_poll_s``
        before sleeping: waking a sleeping CPU costs more than a small step."""
        assert self._sock is not None
        buf = self._inbox
        spin_until = time.perf_counter() + self.busy_poll_s
        deadline = time.monotonic() + self.timeout
        while True:
            if len(buf) >= wire.LENGTH.size:
                end = wire.LENGTH.size + wire.LENGTH.unpack_from(buf)[0]
                if len(buf) >= end:
                    data = bytes(buf[wire.LENGTH.size : end])
                    del buf[:end]
                    return data
            try:
                chunk = self._sock.recv(RECV_BYTES)
            except BlockingIOError:
                if time.perf_counter() >= spin_until:
                    self._wait(deadline)
                else:
                    _yield()  # polite: a busy machine runs the server meanwhile
                continue
            except OSError as err:
                raise self._gone(f"dropped the connection ({_reason(err)})") from None
            if not chunk:
                raise self._gone("closed the connection")
            buf += chunk

    def _call(self, msg_type: int, count: int, *body: bytes) -> Message:
        """Send one request and return its reply; :class:`RemoteError` on an ERROR reply."""
        if self._sock is None:
            raise ServerGone(f"the connection to {self.endpoint} is closed")
        request_id = next(self._ids) & 0xFFFFFFFF
        self._send_all(wire.frame(msg_type, request_id, count, *body))
        data = self._recv_frame()
        try:
            reply = wire.decode(data)
        except WireError as err:
            raise self._gone(f"sent an unreadable reply ({err})") from None
        if reply.type == MessageType.ERROR:
            code, index, text = wire.read_error(reply)
            if msg_type == MessageType.HELLO:
                self.close()  # a refused HELLO (token, version, connection limit): server closes
            raise RemoteError(code, index, text)
        if reply.request_id != request_id or reply.type != msg_type | wire.REPLY_BIT:
            raise self._gone(
                f"answered request {request_id} ({MessageType(msg_type).name}) with "
                f"request {reply.request_id} ({reply.name})"
            )
        return reply

    def close(self) -> None:
        """Close the connection; the server frees every session opened on it."""
        sock, self._sock = self._sock, None
        if self._readable is not None:
            self._readable.close()
            self._readable = None
        if sock is not None:
            sock.close()

    @property
    def closed(self) -> bool:
        return self._sock is None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    # --- the server's controllers --------------------------------------------------------

    @property
    def n_controllers(self) -> int:
        """Controllers the server holds (indices ``0 .. n - 1``)."""
        return self.info.n_controllers

    @property
    def n_inputs(self) -> int:
        """[1] sensor values per vector."""
        return self.info.n_inputs

    @property
    def source(self) -> str:
        """Where the server's controllers came from (train run id, URI or folder)."""
        return str(self.info.details.get("controllers", {}).get("source", ""))

    @property
    def sha256(self) -> str:
        """Manifest digest of the controllers product the server loaded."""
        return str(self.info.details.get("controllers", {}).get("sha256", ""))

    def controllers(self) -> list[RemoteController]:
        """One descriptor per server-side controller (for the ``remote`` evaluate engine)."""
        names = self.info.details.get("controllers", {}).get("names") or []
        return [
            RemoteController(self, i, str(names[i]) if i < len(names) else f"controller_{i}")
            for i in range(self.n_controllers)
        ]

    # --- sessions ------------------------------------------------------------------------

    def open_sessions(self, controllers: Sequence[int] | np.ndarray) -> np.ndarray:
        """Open one session per entry of ``controllers`` (controller indices); return their
        session ids, shape (k,). Every session starts at x = 0."""
        c = np.asarray(controllers, dtype=np.int64).reshape(-1)
        if c.size and (c.min() < 0 or c.max() > 0xFFFFFFFF):
            raise ValueError(f"controller indices must be in [0, {self.n_controllers})")
        return wire.read_ids(self._call(MessageType.OPEN, c.size, wire.ids_body(c)))

    def reset_sessions(self, sessions: Sequence[int] | np.ndarray) -> None:
        """Put ``sessions`` back to x = 0."""
        s = np.asarray(sessions, dtype=np.int64).reshape(-1)
        self._call(MessageType.RESET, s.size, wire.ids_body(s))

    def close_sessions(self, sessions: Sequence[int] | np.ndarray) -> None:
        """Close ``sessions`` (free their state on the server)."""
        s = np.asarray(sessions, dtype=np.int64).reshape(-1)
        self._call(MessageType.CLOSE, s.size, wire.ids_body(s))

    def step(self, sessions: Sequence[int] | np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance ``sessions`` (k,) one step on sensor vectors ``u`` (k, n_inputs), in one
        round trip; return their commands (k, 2): turn [deg], speed [d.u.], unclipped."""
        s = np.asarray(sessions, dtype=np.int64).reshape(-1)
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2 or len(u) != s.size:
            raise ValueError(f"u must have shape ({s.size}, n_inputs), got {u.shape}")
        return wire.read_commands(self._call(MessageType.STEP, s.size, wire.step_body(s, u)))

    def open(self, controller: int = 0) -> RemoteSession:
        """One robot's session on controller index ``controller``."""
        return RemoteSession(self, int(self.open_sessions([controller])[0]), controller)

    def policy(self) -> RemotePolicy:
        """This connection's robots stepped together, with
        :class:`~tmaze.models.batched.BatchedPolicy`'s ``reset(assignment)`` / ``step(u)``.

        The same object on every call, so repeated closed-loop tests on one connection
        reuse (reset) its sessions instead of opening new ones; build ``RemotePolicy(client)``
        for a second, independent set of robots.
        """
        if self._policy is None:
            self._policy = RemotePolicy(self)
        return self._policy


@dataclass
class RemoteSession:
    """One robot: a session of one server-side controller."""

    client: Client
    id: int
    controller: int

    @property
    def n_inputs(self) -> int:
        return self.client.n_inputs

    def step(self, u: np.ndarray) -> np.ndarray:
        """Sensor vector (n_inputs,) -> command (2,): turn [deg], speed [d.u.]."""
        return self.client.step([self.id], np.asarray(u, dtype=np.float64)[None])[0]

    def reset(self) -> None:
        """Reservoir state back to x = 0 (a new episode)."""
        self.client.reset_sessions([self.id])

    def close(self) -> None:
        self.client.close_sessions([self.id])


class RemotePolicy:
    """Robots whose controllers run on the server, stepped with one message per step.

    The same calls as :class:`~tmaze.models.batched.BatchedPolicy`, so the closed loop of
    :mod:`tmaze.evaluate` drives either.
    """

    def __init__(self, client: Client) -> None:
        self.client = client
        self.sessions: np.ndarray | None = None
        self._assignment: np.ndarray | None = None

    @classmethod
    def of(cls, controllers: Sequence[Any]) -> RemotePolicy:
        """The :meth:`Client.policy` of the connection that controllers from
        :meth:`Client.controllers` belong to (all of one server, in index order)."""
        if not controllers or not all(isinstance(c, RemoteController) for c in controllers):
            raise TypeError(
                "evaluator.engine=remote needs the controllers of a tmaze server "
                "(tmaze.serve.connect(endpoint).controllers()), not local ones"
            )
        client = controllers[0].client
        if any(c.client is not client for c in controllers) or [
            c.index for c in controllers
        ] != list(range(len(controllers))):
            raise ValueError("remote controllers must be one server's, in index order")
        return client.policy()

    @property
    def n_inputs(self) -> int:
        return self.client.n_inputs

    def reset(self, assignment: Sequence[int] | np.ndarray) -> None:
        """New episodes at x = 0: robot ``b`` is driven by controller ``assignment[b]``."""
        a = np.asarray(assignment, dtype=np.int64).reshape(-1)
        if self.sessions is not None and np.array_equal(a, self._assignment):
            self.client.reset_sessions(self.sessions)
            return
        self.close()
        self.sessions, self._assignment = self.client.open_sessions(a), a

    def step(self, u: np.ndarray) -> np.ndarray:
        """(B, n_inputs) sensor vectors -> (B, 2) commands [deg, d.u.], one round trip."""
        if self.sessions is None:
            raise RuntimeError("call reset(assignment) before step()")
        return self.client.step(self.sessions, u)

    def close(self) -> None:
        """Close this policy's sessions (if the connection is still open)."""
        if self.sessions is not None and not self.client.closed:
            self.client.close_sessions(self.sessions)
        self.sessions = self._assignment = None


@dataclass(frozen=True)
class RemoteController:
    """A controller held by a server: what :func:`tmaze.stages.check_controllers_fit` and
    the ``remote`` evaluate engine need to know of it."""

    client: Client
    index: int
    name: str

    @property
    def n_inputs(self) -> int:
        return self.client.n_inputs

    def open(self) -> RemoteSession:
        """A new robot session on this controller."""
        return self.client.open(self.index)


def connect(
    endpoint: str,
    token: str | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    busy_poll_s: float = DEFAULT_BUSY_POLL_S,
) -> Client:
    """Connect to a controller server (see :class:`Client`)."""
    return Client(endpoint, token=token, timeout=timeout, busy_poll_s=busy_poll_s)


def _yield() -> None:
    """Give the CPU to any other runnable process (the server, on a busy machine)."""
    if hasattr(os, "sched_yield"):
        os.sched_yield()


def _reason(err: OSError) -> str:
    return err.strerror or type(err).__name__


def remote_tags(client: Client) -> dict[str, str]:
    """MLflow tags of a run whose controllers ran on ``client``'s server."""
    return {
        "tmaze.controllers": client.source,
        "tmaze.controllers_sha256": client.sha256,
        "tmaze.serve.endpoint": client.endpoint,
        "tmaze.serve.engine": str(client.info.details.get("engine", "")),
    }
