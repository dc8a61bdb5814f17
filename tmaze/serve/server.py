"""The controller server: robots connect over TCP, open sessions and step them.

One thread runs a ``selectors`` event loop over the listening socket and every connection.
Each loop iteration reads whatever has arrived on every ready connection, answers the
requests that need no reservoir (HELLO, OPEN, RESET, CLOSE, refusals) at once and in order,
and gathers the STEP requests that are waiting — at most one per connection, so a
connection's replies keep its request order — into **one** engine call over the union of
their sessions; the replies go out before the next read. A client that batches its 300
robots into one STEP message therefore costs one engine call per control step, and several
clients stepping at the same time share one.

Faults are local to the request: a malformed, oversized or otherwise refused request gets an
``ERROR`` reply (:class:`~tmaze.serve.wire.ErrorCode`) and nothing else changes — a refused
STEP steps none of its sessions. A connection that closes frees its sessions; sessions idle
for ``idle_timeout_s`` are closed, as are connections without sessions idle that long;
``max_sessions`` and ``max_connections`` bound memory. :meth:`ControllerServer.stop` (e.g. from
a SIGTERM handler) ends the loop and closes every connection, so clients see the server go.

What a client may hold is bounded too, so that idle or hostile clients cannot lock out the
others (issue 19): a connection that has not completed HELLO (with the right token, if one is
set) ``hello_timeout_s`` after it was accepted is closed; at most ``max_pending_connections``
connections may be without HELLO at once, and a newcomer beyond that (or beyond
``max_connections``) evicts the oldest of them rather than being refused — so every other slot
is kept for clients that said HELLO, and a client that says HELLO at once always gets in;
one connection holds at most ``max_sessions_per_connection`` sessions.
"""

from __future__ import annotations

import errno
import hmac
import logging
import os
import selectors
import socket
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tmaze.config import ServeConfig
from tmaze.serve import wire
from tmaze.serve.engine import SessionEngine
from tmaze.serve.stats import ServerStats
from tmaze.serve.wire import ErrorCode, Message, MessageType, WireError

log = logging.getLogger(__name__)

RECV_BYTES = 1 << 18  # [bytes] read per recv call
# The kernel drops a SYN when the accept queue is full and the client retries only after
# TCP's 1 s initial retransmission timeout: a flood of connections would delay every honest
# client by >= 1 s. The server drains the queue quickly (evicting as needed), so it may be long.
_BACKLOG = 1024
# [s] connections closed before HELLO are logged as one summary line at most this often: a
# flood of them must not flood the log (or block a server whose stderr is a full pipe)
UNHEARD_LOG_INTERVAL_S = 10.0


def _yield() -> None:
    if hasattr(os, "sched_yield"):
        os.sched_yield()


class _Session:
    __slots__ = ("controller", "handle", "last_used")

    def __init__(self, handle: int, controller: int, now: float) -> None:
        self.handle, self.controller, self.last_used = handle, controller, now


@dataclass
class _Refused:
    """A frame refused before it could be parsed (e.g. oversized), queued in request order."""

    request_id: int
    error: WireError


@dataclass
class _PendingStep:
    conn: _Connection
    request_id: int
    sessions: list[_Session]
    handles: np.ndarray
    u: np.ndarray
    arrived: float  # perf_counter() when its last byte was read


class _Connection:
    def __init__(self, sock: socket.socket, peer: str, now: float) -> None:
        self.sock, self.peer = sock, peer
        self.accepted = now  # monotonic [s]: the HELLO deadline counts from here
        self.inbuf, self.outbuf = bytearray(), bytearray()
        self.pending: deque[tuple[float, bytes | _Refused]] = deque()
        self.skip = 0  # bytes of an oversized frame still to discard
        self.hello = False
        self.closing = False  # close once the output is flushed (after a refused HELLO)
        self.sessions: dict[int, _Session] = {}
        self.last_seen = now
        self.reading = True  # False once the client shut its side (EOF): flush, then close


class ListenError(OSError):
    """The server cannot listen where it is told to; ``setting`` names the culprit:
    ``host`` (does not resolve, not this machine's) or ``port`` (taken, not allowed)."""

    def __init__(self, message: str, setting: str) -> None:
        super().__init__(message)
        self.setting = setting

    def __reduce__(self) -> tuple:  # pickles (OSError's own reduce drops ``setting``)
        return type(self), (str(self), self.setting)


def listen(host: str, port: int) -> socket.socket:
    """A non-blocking TCP socket listening on ``host``:``port`` (0: any free port).

    Raises
    ------
    ListenError
        One line, ``cannot listen on host:port: <reason>``.
    """
    try:  # a host that does not resolve fails here, one that is not ours in bind
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except OSError as err:
        raise ListenError(f"cannot listen on {host}:{port}: {err.strerror}", "host") from None
    family, _, _, _, address = infos[0]
    listener = socket.socket(family, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind(address)
    except OSError as err:
        listener.close()
        setting = "host" if err.errno == errno.EADDRNOTAVAIL else "port"
        raise ListenError(f"cannot listen on {host}:{port}: {err.strerror}", setting) from None
    listener.listen(_BACKLOG)
    listener.setblocking(False)
    return listener


class ControllerServer:
    """Serves a session engine's controllers on a TCP socket (protocol: :mod:`~tmaze.serve.wire`).

    Parameters
    ----------
    engine : SessionEngine
        Holds every session's reservoir state and steps them.
    settings : ServeConfig
        ``host``, ``port`` (0: any free port), ``max_sessions``, ``max_connections``,
        ``max_pending_connections``, ``hello_timeout_s`` [s], ``max_sessions_per_connection``,
        ``idle_timeout_s`` [s], ``max_message_bytes``, ``report_interval_s`` [s],
        ``busy_poll_s`` [s].
    token : str, optional
        If given, a client's HELLO must carry exactly this token.
    details : dict, optional
        JSON-serialisable facts sent in the HELLO reply, e.g. ``controllers`` (source,
        sha256, names).

    Examples
    --------
    >>> server = ControllerServer(ReferenceSessions(controllers), settings)  # doctest: +SKIP
    >>> server.bind()  # doctest: +SKIP
    'tcp://127.0.0.1:5757'
    >>> stats = server.serve()  # until server.stop()  # doctest: +SKIP
    """

    def __init__(
        self,
        engine: SessionEngine,
        settings: ServeConfig,
        token: str | None = None,
        details: dict | None = None,
    ) -> None:
        self.engine = engine
        self.settings = settings
        self._token = token.encode() if token else None
        self.info = wire.ServerInfo(
            n_controllers=engine.n_controllers,
            n_inputs=engine.n_inputs,
            n_outputs=wire.N_OUTPUTS,
            max_message_bytes=settings.max_message_bytes,
            max_sessions=settings.max_sessions,
            details={
                "server": "tmaze",
                "protocol": wire.PROTOCOL_VERSION,
                "engine": engine.name,
                "idle_timeout_s": settings.idle_timeout_s,
                "hello_timeout_s": settings.hello_timeout_s,
                "max_sessions_per_connection": settings.max_sessions_per_connection,
                **(details or {}),
            },
        )
        self._hello_body = self.info.body()
        self.stats = ServerStats()
        self._conns: dict[socket.socket, _Connection] = {}
        # connections without HELLO yet, in the order they were accepted (oldest first: the
        # next to reach the HELLO deadline, and the first to be evicted)
        self._pending: dict[_Connection, None] = {}
        # connections with requests waiting: the loop visits only these, not every idle one
        self._ready: dict[_Connection, None] = {}
        self._pending_cap = max(1, min(settings.max_pending_connections, settings.max_connections))
        # accepting at most half the pending slots per loop iteration means a connection
        # accepted in one iteration is still there when the next one reads its HELLO
        self._accept_batch = max(1, self._pending_cap // 2)
        self._unheard: Counter[str] = Counter()  # why -> closed before HELLO since the last line
        self._unheard_logged = -float("inf")  # monotonic [s] of the last summary line
        self._n_sessions = 0
        self._next_id = 1
        self._listener: socket.socket | None = None
        self._selector: Any = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stopping = False
        self.endpoint: str | None = None

    # --- lifecycle -----------------------------------------------------------------------

    def bind(self, listener: socket.socket | None = None) -> str:
        """Open the listening socket (or take ``listener``, one :func:`listen` opened); return
        its ``tcp://host:port`` (the real port if 0)."""
        if self._listener is not None:
            return self.endpoint  # type: ignore[return-value]
        if listener is None:
            listener = listen(self.settings.host, self.settings.port)
        self._listener = listener
        self.endpoint = wire.format_endpoint(self.settings.host, listener.getsockname()[1])
        return self.endpoint

    def stop(self) -> None:
        """End :meth:`serve` soon (safe from a signal handler or another thread)."""
        self._stopping = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass  # already woken, or closed

    @property
    def n_sessions(self) -> int:
        """Sessions open across all connections."""
        return self._n_sessions

    @property
    def n_connections(self) -> int:
        """Open client connections."""
        return len(self._conns)

    @property
    def n_pending(self) -> int:
        """Open connections that have not completed HELLO yet."""
        return len(self._pending)

    @property
    def token_required(self) -> bool:
        """Whether a client's HELLO must carry a token."""
        return self._token is not None

    def serve(self, report: Callable[[dict[str, float]], None] | None = None) -> ServerStats:
        """Run the event loop until :meth:`stop`; return the final counters. A server
        serves once: stopping closes its sockets.

        Parameters
        ----------
        report : callable, optional
            Called with :meth:`ServerStats.metrics` every ``settings.report_interval_s``
            seconds (if > 0), from the loop's thread.
        """
        self.bind()
        assert self._listener is not None
        self._selector = sel = selectors.DefaultSelector()
        sel.register(self._listener, selectors.EVENT_READ, "listener")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        idle = float(self.settings.idle_timeout_s)
        hello = float(self.settings.hello_timeout_s)
        tick = min(1.0, idle / 4)
        interval = float(self.settings.report_interval_s)
        busy_poll = float(self.settings.busy_poll_s)
        next_tick = time.monotonic() + tick
        next_report = time.monotonic() + interval
        last_event = time.perf_counter()
        log.info("serving %d controllers on %s", self.engine.n_controllers, self.endpoint)
        try:
            while not self._stopping:
                # Poll for busy_poll_s after the last event before sleeping (0 by default:
                # on a shared core a polling server misses requests by up to a tick).
                if time.perf_counter() - last_event < busy_poll:
                    timeout = 0.0
                else:
                    wake_at = next_tick
                    if self._pending:  # the oldest connection without HELLO: its deadline
                        wake_at = min(wake_at, next(iter(self._pending)).accepted + hello)
                    timeout = max(0.0, wake_at - time.monotonic())
                events = sel.select(timeout)
                if events:
                    last_event = time.perf_counter()
                elif timeout == 0.0:
                    _yield()  # polite polling: a busy machine runs the clients meanwhile
                accepting = False
                for key, mask in events:
                    if key.data == "listener":
                        accepting = True
                    elif key.data == "wake":
                        self._drain_wake()
                    else:
                        conn = key.data
                        if mask & selectors.EVENT_READ:
                            self._read(conn)
                        if mask & selectors.EVENT_WRITE and conn.sock in self._conns:
                            self._flush(conn)
                self._process()
                # Accept after the HELLOs that have arrived were answered: a newcomer may
                # evict the oldest connection without HELLO, and one whose HELLO is already
                # read must not be that one.
                if accepting:
                    self._accept()
                now = time.monotonic()
                if self._pending:
                    self._expire_hello(now, hello)
                if now >= next_tick:
                    self._expire(now, idle)
                    self._summarise_unheard(now)
                    next_tick = now + tick
                if report is not None and interval > 0 and now >= next_report:
                    try:
                        report(self.stats.metrics())
                    except Exception:  # a tracking hiccup must not stop the robots
                        log.exception("reporting the counters failed; serving on")
                    next_report = now + interval
        finally:
            for conn in list(self._conns.values()):
                self._drop(conn, "server stopping")
            self._summarise_unheard(time.monotonic(), force=True)
            sel.close()
            self._listener.close()
            self._listener = None
            self._wake_r.close()
            self._wake_w.close()
        log.info(
            "stopped: %d sessions served, %d robot-steps",
            self.stats.sessions_opened,
            self.stats.robot_steps,
        )
        return self.stats

    # --- sockets -------------------------------------------------------------------------

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(64):
                pass
        except BlockingIOError:
            pass

    def _accept(self) -> None:
        """Accept waiting connections, at most ``_accept_batch`` (the rest next iteration).

        A newcomer is refused (``CONNECTION_LIMIT``) only when every slot is held by a client
        that said HELLO; otherwise, if the pending slots or all slots are taken, the oldest
        connection without HELLO is evicted to make room — a client that cannot say HELLO
        can delay nobody, and one that says it at once is never locked out.
        """
        assert self._listener is not None
        limit = self.settings.max_connections
        for _ in range(self._accept_batch):
            try:
                sock, address = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # e.g. out of file descriptors: try again next time
                log.warning("accept failed: %s", err)
                return
            peer = wire.format_endpoint(str(address[0]), int(address[1]))
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            full = len(self._conns) >= limit
            if full and not self._pending:
                self.stats.error(ErrorCode.CONNECTION_LIMIT)
                text = f"the server holds its maximum of {limit} connections"
                try:
                    sock.send(wire.error_frame(0, ErrorCode.CONNECTION_LIMIT, text))
                except OSError:
                    pass
                sock.close()
                log.debug("refused %s: %s", peer, text)
                self._note_unheard("refused (every slot held by a client that said HELLO)")
                continue
            if full or len(self._pending) >= self._pending_cap:
                self._evict_oldest_pending()
            sock.setblocking(False)
            conn = _Connection(sock, peer, time.monotonic())
            self._conns[sock] = conn
            self._pending[conn] = None
            self._selector.register(sock, selectors.EVENT_READ, conn)
            self.stats.connections += 1
            log.debug("client %s connected", peer)  # logged at INFO once it says HELLO

    def _evict_oldest_pending(self) -> None:
        conn = next(iter(self._pending))
        self.stats.connections_evicted += 1
        self._note_unheard("evicted for a newer connection")
        self._close_unheard(
            conn,
            ErrorCode.CONNECTION_LIMIT,
            "evicted before HELLO: a newer connection took its slot (this server keeps "
            f"{self.settings.max_connections} slots, at most {self._pending_cap} of them for "
            "connections that have not said HELLO)",
        )

    def _expire_hello(self, now: float, hello: float) -> None:
        """Close the connections that have not completed HELLO ``hello`` [s] after they
        were accepted (oldest first, so only those past the deadline are looked at)."""
        while self._pending:
            conn = next(iter(self._pending))
            if now - conn.accepted < hello:
                return
            self.stats.hello_timeouts += 1
            self._note_unheard(f"without HELLO {hello:g} s after connecting")
            self._close_unheard(
                conn, ErrorCode.UNAUTHORIZED, f"no HELLO within {hello:g} s of connecting"
            )

    def _close_unheard(self, conn: _Connection, code: ErrorCode, text: str) -> None:
        """Tell a connection without HELLO why (one error frame, best effort: it is not
        waited for) and close it."""
        self.stats.error(code)
        # behind whatever replies are still queued, so the client's stream stays parseable
        conn.outbuf += wire.error_frame(0, code, text)
        try:
            conn.sock.send(conn.outbuf)
        except OSError:
            pass
        self._drop(conn, text)

    def _note_unheard(self, why: str) -> None:
        self._unheard[why] += 1
        self._summarise_unheard(time.monotonic())

    def _summarise_unheard(self, now: float, force: bool = False) -> None:
        """One warning for the connections closed before HELLO since the last one, at
        most every ``UNHEARD_LOG_INTERVAL_S`` (each is logged at DEBUG)."""
        if not self._unheard or (not force and now - self._unheard_logged < UNHEARD_LOG_INTERVAL_S):
            return
        reasons = "; ".join(f"{n} {why}" for why, n in self._unheard.most_common())
        log.warning("connections closed before HELLO since the last such line: %s", reasons)
        self._unheard.clear()
        self._unheard_logged = now

    def _read(self, conn: _Connection) -> None:
        try:
            data = conn.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._drop(conn, str(err))
            return
        if not data:
            if conn.outbuf:  # half-closed (shutdown write): its replies still go out first
                conn.reading = False
                self._watch(conn)
                return
            self._drop(conn, "closed by the client")
            return
        arrived = time.perf_counter()
        conn.last_seen = time.monotonic()
        buf = conn.inbuf
        buf += data
        limit = self.settings.max_message_bytes
        while True:
            if conn.skip:
                n = min(conn.skip, len(buf))
                del buf[:n]
                conn.skip -= n
                if conn.skip:
                    break
            if len(buf) < wire.LENGTH.size:
                break
            (size,) = wire.LENGTH.unpack_from(buf)
            if size > limit:
                rid = wire.peek_request_id(bytes(buf[4:12]))
                error = WireError(
                    ErrorCode.TOO_LARGE, f"message of {size} bytes; this server takes <= {limit}"
                )
                conn.pending.append((arrived, _Refused(rid, error)))
                del buf[: wire.LENGTH.size]
                conn.skip = size
                continue
            end = wire.LENGTH.size + size
            if len(buf) < end:
                break
            conn.pending.append((arrived, bytes(buf[wire.LENGTH.size : end])))
            del buf[:end]
        if conn.pending:
            self._ready[conn] = None

    def _send(self, conn: _Connection, data: bytes) -> None:
        conn.outbuf += data

    def _flush(self, conn: _Connection) -> None:
        if conn.outbuf:
            try:
                n = conn.sock.send(conn.outbuf)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as err:
                self._drop(conn, str(err))
                return
            del conn.outbuf[:n]
        if not conn.outbuf and (conn.closing or not conn.reading):
            self._drop(conn, "refused" if conn.closing else "closed by the client")
            return
        self._watch(conn)

    def _watch(self, conn: _Connection) -> None:
        """Select writability while output is queued; stop reading from a client that does
        not read its replies (its queued output is then bounded by a few messages)."""
        events = (selectors.EVENT_READ if self._reads_from(conn) else 0) | (
            selectors.EVENT_WRITE if conn.outbuf else 0
        )
        key = self._selector.get_key(conn.sock)
        if key.events != events:
            self._selector.modify(conn.sock, events, conn)

    def _reads_from(self, conn: _Connection) -> bool:
        """Whether the server takes input from ``conn`` now: not after its EOF, nor while
        more than a few messages of its replies wait unread by it."""
        return conn.reading and len(conn.outbuf) < 4 * self.settings.max_message_bytes

    def _has_unread_input(self, conn: _Connection) -> bool:
        """Whether ``conn`` sent bytes this server takes but has not read yet."""
        if conn.pending:
            return True
        if not self._reads_from(conn):
            return False
        try:
            return bool(conn.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
        except OSError:  # nothing waiting (EAGAIN), or the next read finds the error
            return False

    def _drop(self, conn: _Connection, why: str) -> None:
        if self._conns.pop(conn.sock, None) is None:
            return
        self._pending.pop(conn, None)
        self._ready.pop(conn, None)
        try:
            self._selector.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        freed = len(conn.sessions)
        for session in conn.sessions.values():
            self.engine.close(session.handle)
        conn.sessions.clear()
        conn.pending.clear()
        self._n_sessions -= freed
        self.stats.sessions_dropped += freed
        # only clients that said HELLO are worth a line each (the others: _summarise_unheard)
        level = logging.INFO if conn.hello else logging.DEBUG
        log.log(level, "client %s left (%s): %d sessions freed", conn.peer, why, freed)

    # --- requests ------------------------------------------------------------------------

    def _process(self) -> None:
        """Answer everything that has arrived; STEP requests waiting together share one
        engine call (one per connection per round, so each connection's order holds).

        Only connections with requests waiting are visited, so a thousand idle connections
        cost nothing per request of the busy ones.
        """
        ready = self._ready
        while ready:
            batch: list[_PendingStep] = []
            for conn in list(ready):
                while conn.pending and not conn.closing and conn.sock in self._conns:
                    arrived, item = conn.pending.popleft()
                    step = self._handle(conn, item, arrived)
                    if step is not None:
                        batch.append(step)
                        break
            if batch:
                self._step(batch)
            for conn in list(ready):
                if conn.sock in self._conns:
                    self._flush(conn)  # may drop it (a refused HELLO)
                if not conn.pending or conn.closing or conn.sock not in self._conns:
                    ready.pop(conn, None)

    def _refuse(self, conn: _Connection, request_id: int, err: WireError) -> None:
        self.stats.error(err.code)
        self._send(conn, wire.error_frame(request_id, err.code, str(err), err.index))

    def _handle(
        self, conn: _Connection, item: bytes | _Refused, arrived: float
    ) -> _PendingStep | None:
        """Answer one request, or return it if it is a valid STEP (to run in the batch)."""
        self.stats.requests += 1
        if isinstance(item, _Refused):
            self._refuse(conn, item.request_id, item.error)
            return None
        try:
            msg = wire.decode(item)
        except WireError as err:
            self._refuse(conn, wire.peek_request_id(item), err)
            if err.code == ErrorCode.VERSION and not conn.hello:
                conn.closing = True  # a client of another protocol version cannot go on
            return None
        try:
            if msg.type == MessageType.HELLO:
                self._hello(conn, msg)
                return None
            if not conn.hello:
                raise WireError(ErrorCode.UNAUTHORIZED, "send HELLO first")
            if msg.type == MessageType.STEP:
                return self._check_step(conn, msg, arrived)
            if msg.type == MessageType.OPEN:
                self._open(conn, msg)
            elif msg.type == MessageType.RESET:
                for session in self._sessions_of(conn, msg, wire.read_ids(msg)):
                    self.engine.reset(session.handle)
                    session.last_used = time.monotonic()
                self._send(conn, wire.frame(msg.type | wire.REPLY_BIT, msg.request_id, msg.count))
            elif msg.type == MessageType.CLOSE:
                ids = wire.read_ids(msg)
                for sid, session in zip(
                    ids.tolist(), self._sessions_of(conn, msg, ids), strict=True
                ):
                    self.engine.close(session.handle)
                    del conn.sessions[sid]
                    self._n_sessions -= 1
                    self.stats.sessions_closed += 1
                self._send(conn, wire.frame(msg.type | wire.REPLY_BIT, msg.request_id, msg.count))
            else:
                raise WireError(ErrorCode.UNKNOWN_TYPE, f"unknown message type 0x{msg.type:02x}")
        except WireError as err:
            self._refuse(conn, msg.request_id, err)
        except Exception as err:  # a bug must not take the other robots down
            log.exception("request %s of %s failed", msg.name, conn.peer)
            self._refuse(conn, msg.request_id, WireError(ErrorCode.INTERNAL, repr(err)))
        return None

    def _hello(self, conn: _Connection, msg: Message) -> None:
        if self._token is not None and not hmac.compare_digest(msg.body, self._token):
            conn.closing = True
            log.warning("client %s: wrong or missing token; closing", conn.peer)
            raise WireError(ErrorCode.UNAUTHORIZED, "wrong or missing token")
        conn.hello = True
        self._pending.pop(conn, None)  # it holds a client's slot now: no deadline, no eviction
        log.info("client %s connected", conn.peer)
        reply = MessageType.HELLO | wire.REPLY_BIT
        self._send(conn, wire.frame(reply, msg.request_id, 0, self._hello_body))

    def _open(self, conn: _Connection, msg: Message) -> None:
        controllers = wire.read_ids(msg)
        n_controllers = self.engine.n_controllers
        bad = np.flatnonzero(controllers >= n_controllers)
        if bad.size:
            i = int(bad[0])
            raise WireError(
                ErrorCode.BAD_CONTROLLER,
                f"item {i}: controller {controllers[i]}; this server has 0..{n_controllers - 1}",
                i,
            )
        quota, held = self.settings.max_sessions_per_connection, len(conn.sessions)
        if held + len(controllers) > quota:
            raise WireError(
                ErrorCode.SESSION_LIMIT,
                f"{len(controllers)} more sessions would exceed this connection's quota of "
                f"{quota} ({held} open on it)",
                max(0, quota - held),  # the first item beyond the quota
            )
        limit = self.settings.max_sessions
        if self._n_sessions + len(controllers) > limit:
            raise WireError(
                ErrorCode.SESSION_LIMIT,
                f"{len(controllers)} more sessions would exceed the server's {limit} "
                f"({self._n_sessions} open)",
            )
        now = time.monotonic()
        ids = np.empty(len(controllers), dtype=np.int64)
        for i, c in enumerate(controllers.tolist()):
            sid = self._next_id
            self._next_id = self._next_id + 1 if self._next_id < 0xFFFFFFFF else 1
            conn.sessions[sid] = _Session(self.engine.open(c), c, now)
            ids[i] = sid
        self._n_sessions += len(ids)
        self.stats.sessions_opened += len(ids)
        self.stats.sessions_peak = max(self.stats.sessions_peak, self._n_sessions)
        reply = MessageType.OPEN | wire.REPLY_BIT
        self._send(conn, wire.frame(reply, msg.request_id, len(ids), wire.ids_body(ids)))

    def _sessions_of(self, conn: _Connection, msg: Message, ids: np.ndarray) -> list[_Session]:
        """The sessions ``ids`` of this connection, refusing unknown or repeated ones."""
        sessions = conn.sessions
        try:
            found = [sessions[sid] for sid in ids.tolist()]
        except KeyError:
            i = next(i for i, sid in enumerate(ids.tolist()) if sid not in sessions)
            raise WireError(
                ErrorCode.UNKNOWN_SESSION,
                f"{msg.name} item {i}: session {ids[i]} is not open on this connection "
                "(never opened, closed, or expired after the idle timeout)",
                i,
            ) from None
        if len(set(ids.tolist())) != len(found):
            seen: set[int] = set()
            for i, sid in enumerate(ids.tolist()):
                if sid in seen:
                    raise WireError(
                        ErrorCode.DUPLICATE_SESSION,
                        f"{msg.name} item {i}: session {sid} listed twice",
                        i,
                    )
                seen.add(sid)
        return found

    def _check_step(self, conn: _Connection, msg: Message, arrived: float) -> _PendingStep:
        ids, u = wire.read_step(msg)
        n_inputs = self.engine.n_inputs
        if u.shape[1] != n_inputs:
            raise WireError(
                ErrorCode.BAD_WIDTH,
                f"STEP vectors of {u.shape[1]} inputs; the controllers read {n_inputs}",
            )
        sessions = self._sessions_of(conn, msg, ids)
        finite = np.isfinite(u).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise WireError(
                ErrorCode.NOT_FINITE,
                f"STEP item {i} (session {ids[i]}): sensor vector holds NaN or inf; "
                "no session was stepped",
                i,
            )
        handles = np.fromiter((s.handle for s in sessions), dtype=np.int64, count=len(sessions))
        return _PendingStep(conn, msg.request_id, sessions, handles, u, arrived)

    def _step(self, batch: list[_PendingStep]) -> None:
        """One engine call for every waiting STEP; replies in each request's order."""
        handles = np.concatenate([p.handles for p in batch]) if len(batch) > 1 else batch[0].handles
        u = np.concatenate([p.u for p in batch]) if len(batch) > 1 else batch[0].u
        start = time.perf_counter()
        try:
            y = self.engine.step(handles, u)
        except Exception as err:
            log.exception("engine step of %d sessions failed", len(handles))
            for p in batch:
                self._refuse(p.conn, p.request_id, WireError(ErrorCode.INTERNAL, repr(err)))
            return
        self.stats.engine.add(time.perf_counter() - start)
        self.stats.batches += 1
        now = time.monotonic()
        reply = MessageType.STEP | wire.REPLY_BIT
        row = 0
        for p in batch:
            k = len(p.handles)
            body = wire.commands_body(y[row : row + k])
            row += k
            self._send(p.conn, wire.frame(reply, p.request_id, k, body))
            self._flush(p.conn)
            self.stats.latency.add(time.perf_counter() - p.arrived)
            for session in p.sessions:
                session.last_used = now
            self.stats.step_requests += 1
            self.stats.robot_steps += k

    def _expire(self, now: float, idle: float) -> None:
        """Close sessions unused for ``idle`` seconds, then connections left with none that
        have been silent that long (e.g. never said HELLO).

        A connection whose input waits unread is judged after it is read: a server kept
        from reading (another client's flood taking a long round, or the process
        descheduled on a loaded machine) must not call a client idle that spoke meanwhile.
        One that does not read its replies is not read from, so this does not keep it.
        """
        for conn in list(self._conns.values()):
            if self._has_unread_input(conn):
                continue
            stale = [sid for sid, s in conn.sessions.items() if now - s.last_used > idle]
            for sid in stale:
                self.engine.close(conn.sessions.pop(sid).handle)
            if stale:
                self._n_sessions -= len(stale)
                self.stats.sessions_expired += len(stale)
                log.info("client %s: %d idle sessions expired", conn.peer, len(stale))
            if not conn.sessions and now - conn.last_seen > idle:
                self._drop(conn, f"idle for {idle:g} s")
