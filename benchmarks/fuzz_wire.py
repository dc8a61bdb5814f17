"""Fuzz the controller server's wire protocol against a real running server (issue 19).

    python -m benchmarks.fuzz_wire            # every attack family, ~500 cases, ~1-2 min
    python -m benchmarks.fuzz_wire --quick    # one case per family, a few seconds of fuzzing

It trains two small controllers in process, writes them as a controllers product and starts
the real stage ``python -m pipelines.serve`` on them (``benchmarks.realtime.served``: its own
process, localhost, tracking off, a token required, short deadlines: ``SERVER_OVERRIDES``).
Then it attacks the server over TCP: every case is generated from ``--seed`` (a numpy
Generator per family and case, so a run's bytes are the same on every run) and belongs to
one family of :data:`FAMILIES` — random bytes, mutated header fields, truncated frames then
close, truncated frames then silence, oversized lengths, NaN / inf / subnormal / huge floats
in STEP bodies, wrong session ids, HELLO attacks, OPEN beyond the quota, pipelined floods,
interleaved valid and invalid requests, slowloris, half-close, abrupt RST.

The oracle is :class:`Model`, the protocol of ``docs/serve.md`` as a stream simulator: fed
the exact bytes a case sends, it says which replies must come back, in which order (every
refusal with its documented code and item index, every STEP reply bit for bit as the
controller's own ``Model.step`` gives it on that session's inputs since its last reset),
and whether the server must close. Every case ends as one of :data:`KINDS`:

* ``refused``: every reply was the predicted well-formed error (or the server closed where
  the docs say so: a wrong token, another version before HELLO, the HELLO deadline, the idle
  deadline), and the state the model tracks was unchanged (the case's probe request after
  the attack is answered as if the attack never came);
* ``answered``: the attack was valid input (subnormal floats, a duplicate HELLO, a flood of
  valid requests, ...) and every reply was right;
* ``traceback``: an ``INTERNAL`` reply, or a traceback / ERROR line in the server's log;
* ``crash``: the server process died;
* ``hang``: a predicted reply (or close) did not come within ``REPLY_TIMEOUT_S`` (silence
  cases: the deadline plus ``DEADLINE_MARGIN_S``);
* ``nonsense``: a reply that does not parse or is not the predicted one, a reply the model
  did not predict, state changed by a refused request, a victim connection's session
  stepped wrong (a background client steps two sessions every 0.1 s throughout and checks
  every reply), or a control client that could not connect, HELLO, OPEN and STEP (outputs
  checked) within 1 s after a batch.

Counts per kind and per family are printed and written to
``benchmarks/fuzz_wire_results.json`` with the command, the seed and every case that is
neither refused nor answered. ``tests/test_fuzz_wire.py`` runs a few cases of each family
against a server in a thread of the test process (the same ``ControllerServer``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported anywhere, and for the server process

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import select  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from tmaze.serve import wire  # noqa: E402
from tmaze.serve.wire import ErrorCode, MessageType  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KINDS = ("refused", "answered", "traceback", "crash", "hang", "nonsense")
CLEAN = ("refused", "answered")
TOKEN = "fuzz-wire-token"
T_TABLE = 64  # steps of the deterministic sensor sequence of each controller
REPLY_TIMEOUT_S = 3.0  # [s] a predicted reply later than this is a hang
DEADLINE_MARGIN_S = 3.0  # [s] silence cases: the server must close within deadline + this
CONTROL_WITHIN_S = 1.0  # [s] connect + HELLO + OPEN + STEP of the control client
VICTIM_PERIOD_S = 0.1  # [s] the victim client steps its sessions this often
BATCH = 10  # cases between two control-client checks
HALF_CLOSE_HELLOS = 20000  # pipelined HELLOs of a slow-reader half-close case (at most)
WORKERS = 6  # concurrent cases of the slow families (< max_pending_connections)

#: The server the CLI starts: a token, short deadlines (silence cases wait for them), a
#: quota of 4 sessions per connection, 64 KiB messages (oversized frames are cheap to send).
SERVER_OVERRIDES = (
    "serve.require_token=true",
    "serve.hello_timeout_s=1",
    "serve.idle_timeout_s=2",
    "serve.max_sessions_per_connection=4",
    "serve.max_message_bytes=65536",
)
CELL = [
    "env=A",
    "robot=sensors7",
    "tracking=off",
    "protocol.reservoirs=2",
    "demonstrator.n_demos=6",
    "model.nodes.reservoir.units=60",
]


class Verdict(Exception):
    """Ends a case early with a kind of :data:`KINDS` other than the clean ones."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(detail)
        self.kind, self.detail = kind, detail


# --- the context a case runs in ---------------------------------------------------------


@dataclass
class Limits:
    """What the server announced in HELLO, and its deadlines."""

    n_controllers: int
    n_inputs: int
    quota: int
    max_message_bytes: int
    hello_timeout_s: float
    idle_timeout_s: float


class Reference:
    """Each controller's own ``Model.step`` (reservoirpy), the oracle of every STEP reply:
    the commands of a session are its controller's outputs on the session's inputs since its
    last reset, from x = 0. Thread-safe (one lock), memoised."""

    def __init__(self, controllers: Sequence[Any], seed: int) -> None:
        self.controllers = list(controllers)
        n = int(self.controllers[0].n_inputs)
        rng = np.random.default_rng([seed, 0xC0])
        self.table = rng.random((len(self.controllers), T_TABLE, n))
        self._lock = threading.Lock()
        self._memo: dict[tuple[int, bytes], np.ndarray] = {}

    def outputs(self, controller: int, history: Sequence[np.ndarray]) -> np.ndarray:
        """(len(history), 2) commands of ``controller`` stepped through ``history``."""
        key = (controller, b"".join(np.asarray(h, "<f8").tobytes() for h in history))
        with self._lock:
            if key not in self._memo:
                c = self.controllers[controller]
                c.reset()
                self._memo[key] = np.array([c.step(np.asarray(u)) for u in history])
            return self._memo[key]


class Target:
    """A running server: where it is, whether it lives, what went wrong in its log."""

    endpoint: str

    def alive(self) -> bool:
        raise NotImplementedError

    def log_problems(self) -> list[str]:
        """Traceback / ERROR lines logged since the last call."""
        raise NotImplementedError


class ProcessTarget(Target):
    """``python -m pipelines.serve`` started by ``benchmarks.realtime.served``."""

    def __init__(self, endpoint: str, log_path: Path) -> None:
        self.endpoint, self.log_path, self._offset = endpoint, log_path, 0

    def alive(self) -> bool:
        try:
            socket.create_connection(wire.parse_endpoint(self.endpoint), timeout=2).close()
        except OSError:
            return False
        return True

    def log_problems(self) -> list[str]:
        with open(self.log_path, "rb") as f:
            f.seek(self._offset)
            new = f.read()
        self._offset += len(new)
        lines = new.decode("utf-8", "replace").splitlines()
        return [ln for ln in lines if "Traceback" in ln or "[ERROR]" in ln or "[CRITICAL]" in ln]


class ThreadTarget(Target, logging.Handler):
    """A :class:`~tmaze.serve.server.ControllerServer` serving in a thread of this process
    (what the tests use): alive while its thread runs; ERROR records of ``tmaze.serve``."""

    def __init__(self, server: Any, thread: threading.Thread) -> None:
        logging.Handler.__init__(self, logging.ERROR)
        self.endpoint, self.thread = server.endpoint, thread
        self._records: list[str] = []
        logging.getLogger("tmaze.serve").addHandler(self)

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if record.exc_info:
            text += " | Traceback: " + repr(record.exc_info[1])
        self._records.append(text)

    def alive(self) -> bool:
        return self.thread.is_alive()

    def log_problems(self) -> list[str]:
        out, self._records = self._records, []
        return out

    def detach(self) -> None:
        logging.getLogger("tmaze.serve").removeHandler(self)


@dataclass
class Context:
    target: Target
    token: bytes
    limits: Limits
    ref: Reference
    victim_ids: list[int] = field(default_factory=list)

    @property
    def address(self) -> tuple[str, int]:
        return wire.parse_endpoint(self.target.endpoint)


# --- the protocol as a stream simulator -------------------------------------------------


@dataclass
class Expect:
    """One reply the server must send: an answer of ``type`` or an error of one of
    ``codes`` (code -> item index, None: any index), for request ``rid`` (or any of
    ``rids``). ``check`` verifies an answer's body (returns a problem or None)."""

    rid: int
    what: str  # the request, for messages
    type: int | None = None
    codes: dict[int, int | None] = field(default_factory=dict)
    check: Callable[[wire.Message], str | None] | None = None
    rids: tuple[int, ...] = ()
    closes: bool = False  # the server closes after this reply


class _Slot:
    __slots__ = ("controller", "history", "id")

    def __init__(self, controller: int, sid: int | None) -> None:
        self.controller, self.id, self.history = controller, sid, []


class Model:
    """What ``docs/serve.md`` says the server does with a byte stream, connection-local.

    :meth:`feed` takes bytes in the order they are sent and returns the replies they must
    produce. Session ids are the server's choice: an OPEN's ids are learnt when its reply
    is checked (a frame that names them can only be built after that).
    """

    def __init__(self, ctx: Context) -> None:
        self.ctx, self.lim = ctx, ctx.limits
        self.buf = bytearray()
        self.skip = 0
        self.hello = False
        self.closed = False
        self.slots: list[_Slot] = []

    # -- state the case builders read --
    def ids(self) -> list[int]:
        return [s.id for s in self.slots if s.id is not None]

    def next_u(self, sid: int) -> np.ndarray:
        slot = self._slot(sid)
        assert slot is not None
        return self.ctx.ref.table[slot.controller, len(slot.history) % T_TABLE]

    def in_sync(self) -> bool:
        return not self.buf and not self.skip and not self.closed

    def _slot(self, sid: int) -> _Slot | None:
        return next((s for s in self.slots if s.id == sid), None)

    # -- the stream --
    def feed(self, data: bytes) -> list[Expect]:
        out: list[Expect] = []
        if self.closed:
            return out
        buf = self.buf
        buf += data
        limit = self.lim.max_message_bytes
        while not self.closed:
            if self.skip:
                n = min(self.skip, len(buf))
                del buf[:n]
                self.skip -= n
                if self.skip:
                    break
            if len(buf) < 4:
                break
            (size,) = wire.LENGTH.unpack_from(buf)
            if size > limit:
                rid = int.from_bytes(buf[8:12], "little") if len(buf) >= 12 else 0
                codes = {ErrorCode.TOO_LARGE: None}
                out.append(Expect(rid, f"{size}-byte frame", codes=codes, rids=(rid, 0)))
                del buf[:4]
                self.skip = size
                continue
            if len(buf) < 4 + size:
                break
            msg = bytes(buf[4 : 4 + size])
            del buf[: 4 + size]
            out.append(self._message(msg))
        if self.closed:
            buf.clear()
            self.skip = 0
        return out

    def _error(self, rid: int, what: str, codes: dict, closes: bool = False) -> Expect:
        return Expect(rid, what, codes=codes, closes=closes)

    def _message(self, data: bytes) -> Expect:
        if len(data) < wire.HEADER.size:
            rid = int.from_bytes(data[4:8], "little") if len(data) >= 8 else 0
            return self._error(rid, f"{len(data)}-byte message", {ErrorCode.MALFORMED: None})
        magic, version, kind, rid, count = wire.HEADER.unpack_from(data)
        body = data[wire.HEADER.size :]
        if magic != wire.MAGIC:
            return self._error(rid, f"magic {magic!r}", {ErrorCode.MALFORMED: None})
        if version != wire.PROTOCOL_VERSION:
            closes = not self.hello
            self.closed = closes
            return self._error(rid, f"version {version}", {ErrorCode.VERSION: None}, closes)
        what = f"type 0x{kind:02x} k={count}"
        if kind == MessageType.HELLO:
            if self.ctx.token and body != self.ctx.token:
                self.closed = True
                return self._error(rid, "HELLO, wrong token", {ErrorCode.UNAUTHORIZED: None}, True)
            self.hello = True
            return Expect(rid, "HELLO", type=kind, check=self._check_hello)
        if not self.hello:
            return self._error(rid, what + " before HELLO", {ErrorCode.UNAUTHORIZED: None})
        if kind == MessageType.STEP:
            return self._step(rid, count, body)
        if kind in (MessageType.OPEN, MessageType.RESET, MessageType.CLOSE):
            if len(body) != 4 * count:
                return self._error(rid, what + " body size", {ErrorCode.MALFORMED: None})
            ids = np.frombuffer(body, "<u4").astype(np.int64).tolist()
            if kind == MessageType.OPEN:
                return self._open(rid, ids)
            return self._reset_or_close(rid, kind, ids)
        return self._error(rid, what, {ErrorCode.UNKNOWN_TYPE: None})

    def _check_hello(self, msg: wire.Message) -> str | None:
        try:
            info = wire.ServerInfo.read(msg)
        except wire.WireError as err:
            return f"HELLO reply: {err}"
        lim = self.lim
        got = (info.n_controllers, info.n_inputs, info.n_outputs, info.max_message_bytes)
        if got != (lim.n_controllers, lim.n_inputs, 2, lim.max_message_bytes) or msg.count:
            return f"HELLO reply fields {got}, count {msg.count}"
        return None

    def _session_codes(self, ids: list[int]) -> dict[int, int | None]:
        codes: dict[int, int | None] = {}
        open_ids = set(self.ids())
        unknown = next((i for i, s in enumerate(ids) if s not in open_ids), None)
        if unknown is not None:
            codes[ErrorCode.UNKNOWN_SESSION] = unknown
        seen: set[int] = set()
        for i, s in enumerate(ids):
            if s in seen and s in open_ids:
                codes[ErrorCode.DUPLICATE_SESSION] = i
                break
            seen.add(s)
        if len(set(ids)) != len(ids) and ErrorCode.DUPLICATE_SESSION not in codes:
            # a repeated id is refused as a duplicate or as unknown, whichever is checked first
            codes[ErrorCode.DUPLICATE_SESSION] = None
        return codes

    def _step(self, rid: int, count: int, body: bytes) -> Expect:
        what = f"STEP k={count}"
        if len(body) < 4:
            return self._error(rid, what + " without width", {ErrorCode.MALFORMED: None})
        (width,) = struct.unpack_from("<I", body)
        if len(body) != 4 + 4 * count + 8 * count * width:
            return self._error(rid, what + " body size", {ErrorCode.MALFORMED: None})
        ids = np.frombuffer(body, "<u4", count=count, offset=4).astype(np.int64).tolist()
        u = np.frombuffer(body, "<f8", offset=4 + 4 * count).reshape(count, width)
        codes: dict[int, int | None] = {}
        if width != self.lim.n_inputs:
            codes[ErrorCode.BAD_WIDTH] = None
        codes |= self._session_codes(ids)
        finite = np.isfinite(u).all(axis=1)
        if not finite.all():
            codes[ErrorCode.NOT_FINITE] = int(np.flatnonzero(~finite)[0])
        if codes:
            return self._error(rid, what, codes)
        slots = [self._slot(s) for s in ids]
        expected = np.empty((count, 2))
        for j, slot in enumerate(slots):
            assert slot is not None
            slot.history.append(u[j].copy())
            expected[j] = self.ctx.ref.outputs(slot.controller, slot.history)[-1]

        def check(msg: wire.Message) -> str | None:
            try:
                got = wire.read_commands(msg)
            except wire.WireError as err:
                return str(err)
            if not np.array_equal(got, expected, equal_nan=True):
                return f"STEP commands {got.tolist()} != controller's own {expected.tolist()}"
            return None

        return Expect(rid, what, type=MessageType.STEP, check=check)

    def _open(self, rid: int, controllers: list[int]) -> Expect:
        what = f"OPEN k={len(controllers)}"
        codes: dict[int, int | None] = {}
        bad = next((i for i, c in enumerate(controllers) if c >= self.lim.n_controllers), None)
        if bad is not None:
            codes[ErrorCode.BAD_CONTROLLER] = bad
        held = len(self.slots)
        if held + len(controllers) > self.lim.quota:
            codes[ErrorCode.SESSION_LIMIT] = max(0, self.lim.quota - held)
        if codes:
            return self._error(rid, what, codes)
        new = [_Slot(c, None) for c in controllers]
        self.slots += new

        def check(msg: wire.Message) -> str | None:
            if msg.count != len(new) or len(msg.body) != 4 * len(new):
                return f"OPEN reply of {msg.count} ids in {len(msg.body)} bytes; sent {len(new)}"
            got = np.frombuffer(msg.body, "<u4").astype(np.int64).tolist()
            if len(set(got)) != len(got) or 0 in got or set(got) & set(self.ids()):
                return f"OPEN reply ids {got} (repeated, 0, or already open)"
            for slot, sid in zip(new, got, strict=True):
                slot.id = sid
            return None

        return Expect(rid, what, type=MessageType.OPEN, check=check)

    def _reset_or_close(self, rid: int, kind: int, ids: list[int]) -> Expect:
        name = MessageType(kind).name
        codes = self._session_codes(ids)
        if codes:
            return self._error(rid, f"{name} k={len(ids)}", codes)
        for sid in ids:
            slot = self._slot(sid)
            assert slot is not None
            if kind == MessageType.RESET:
                slot.history = []
            else:
                self.slots.remove(slot)
        k = len(ids)

        def check(msg: wire.Message) -> str | None:
            if msg.count != k or msg.body:
                return f"{name} reply count {msg.count}, {len(msg.body)} body bytes; sent {k}"
            return None

        return Expect(rid, f"{name} k={k}", type=kind, check=check)


# --- one connection ---------------------------------------------------------------------


class Wire:
    """A client socket that sends exactly the bytes it is given and reads replies strictly:
    every frame must parse as a v1 reply."""

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.started = time.monotonic()
        try:
            self.sock = socket.create_connection(ctx.address, timeout=REPLY_TIMEOUT_S)
        except OSError as err:
            raise Verdict("nonsense", f"cannot connect: {err}") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)
        self.inbuf = bytearray()
        self.eof: str | None = None  # "eof" / "reset" once the server is gone
        self.recv_pause = 0.0  # [s] before each read of at most 64 KiB (a slow reader)
        self.lazy = False  # while sending, read only when the server takes no more bytes
        self.replies: list[wire.Message] = []

    def send(self, data: bytes, pace: float = 0.0, chunk: int = 0) -> bool:
        """Send ``data`` (one byte every ``pace`` s, or in ``chunk``-byte pieces), reading
        replies meanwhile (as a pipelining client must: the server stops reading from a
        client that does not read); False if the server closed before all of it went out."""
        view, i = memoryview(data), 0
        step = 1 if pace else (chunk or 1 << 16)
        progress = time.monotonic()
        while i < len(view):
            if self.eof is not None:
                return False
            readable, writable, _ = select.select([self.sock], [self.sock], [], 0.05)
            if readable and not (self.lazy and writable):
                self._drain(0.0)
            if writable and self.eof is None:
                try:
                    n = self.sock.send(view[i : i + step])
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError:
                    self._drain(0.2)
                    return False
                i += n
                if n:
                    progress = time.monotonic()
                    if pace:
                        self._drain(pace, full=True)
            if time.monotonic() - progress > REPLY_TIMEOUT_S:
                raise Verdict("hang", f"the server took no byte for {REPLY_TIMEOUT_S:g} s")
        return True

    def _drain(self, timeout: float, full: bool = False) -> None:
        """Read what arrives within ``timeout`` s into :attr:`replies`: until the first
        bytes have come and no more are waiting, or (``full``) for all of ``timeout``."""
        end = time.monotonic() + timeout
        while self.eof is None:
            left = end - time.monotonic()
            readable, _, _ = select.select([self.sock], [], [], max(0.0, left))
            if readable:
                if self.recv_pause:
                    time.sleep(self.recv_pause)
                try:
                    data = self.sock.recv(1 << 16)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    self.eof = "reset"
                    return
                if not data:
                    self.eof = "eof"
                    return
                self.inbuf += data
                self._frames()
                if not full:
                    end = time.monotonic()  # take what is waiting, then return
                continue
            if left <= 0:
                return

    def _frames(self) -> None:
        buf = self.inbuf
        while len(buf) >= 4:
            (size,) = wire.LENGTH.unpack_from(buf)
            if size < wire.HEADER.size or size > (1 << 26):
                raise Verdict("nonsense", f"reply frame of {size} bytes")
            if len(buf) < 4 + size:
                return
            data = bytes(buf[4 : 4 + size])
            del buf[: 4 + size]
            try:
                msg = wire.decode(data)
            except wire.WireError as err:
                raise Verdict("nonsense", f"reply does not parse: {err}") from None
            self.replies.append(msg)

    def next(self, timeout: float) -> wire.Message | None:
        """The next reply, or None when the server closed; :class:`Verdict` hang if
        nothing came within ``timeout``."""
        end = time.monotonic() + timeout
        while not self.replies and self.eof is None:
            if time.monotonic() > end:
                raise Verdict("hang", f"no reply and no close within {timeout:g} s")
            self._drain(min(0.05, max(0.0, end - time.monotonic())))
        if self.replies:
            return self.replies.pop(0)
        return None

    def close(self, how: str = "close") -> None:
        with contextlib.suppress(OSError):
            if how == "rst":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.sock.close()


def _pre_hello_deadline(ctx: Context, w: Wire, hello: bool, msg: wire.Message | None) -> bool:
    """``msg`` is the server's unprompted HELLO-deadline refusal, which may replace any
    reply of a connection that had not completed HELLO (``hello``) once the deadline has
    passed."""
    if hello or time.monotonic() - w.started < 0.9 * ctx.limits.hello_timeout_s:
        return False
    if msg is None:
        return True  # closed at the deadline (its message may be lost behind our RST)
    if msg.type != MessageType.ERROR or msg.request_id != 0:
        return False
    return wire.read_error(msg)[0] == ErrorCode.UNAUTHORIZED


def _verify(
    ctx: Context, w: Wire, model: Model, expects: list[Expect], stats: dict, hello: bool
) -> None:
    """Read one reply per expectation and check it; raise :class:`Verdict` on any
    difference. Sets ``stats['closed']`` when the server closed as predicted (or at the
    HELLO deadline) and counts answers and refusals. ``hello``: whether the connection had
    completed HELLO before these requests were sent."""
    for e in expects:
        msg = w.next(REPLY_TIMEOUT_S)
        if _pre_hello_deadline(ctx, w, hello, msg):
            stats["deadline"] = True
            model.closed = True
            _expect_close(w, REPLY_TIMEOUT_S)
            return
        if msg is None:
            raise Verdict("nonsense", f"closed by the server before the reply to {e.what}")
        _check(msg, e)
        stats["answers" if e.type is not None else "refusals"] += 1
        hello = hello or e.what == "HELLO"
        if e.closes:
            _expect_close(w, REPLY_TIMEOUT_S)
            stats["closed"] = True
            return


def _check(msg: wire.Message, e: Expect) -> None:
    if msg.request_id != e.rid and msg.request_id not in e.rids:
        raise Verdict("nonsense", f"reply to request {msg.request_id}; expected {e.rid} ({e.what})")
    if msg.type == MessageType.ERROR:
        code, index, text = wire.read_error(msg)
        if code == ErrorCode.INTERNAL:
            raise Verdict("traceback", f"INTERNAL to {e.what}: {text}")
        if code not in e.codes:
            try:
                name = ErrorCode(code).name
            except ValueError:
                name = f"undocumented code {code}"
            want = sorted(ErrorCode(c).name for c in e.codes) or "an answer"
            raise Verdict("nonsense", f"{e.what}: got {name} ({text}); expected {want}")
        want_index = e.codes[code]
        index = None if index == wire.NO_INDEX else index
        if want_index is not None and index != want_index:
            raise Verdict("nonsense", f"{e.what}: {text} names item {index}; expected {want_index}")
        return
    if e.type is None:
        raise Verdict("nonsense", f"{e.what}: answered ({msg.name}) where a refusal was due")
    if msg.type != e.type | wire.REPLY_BIT:
        raise Verdict("nonsense", f"{e.what}: reply type 0x{msg.type:02x}")
    problem = e.check(msg) if e.check else None
    if problem:
        raise Verdict("nonsense", f"{e.what}: {problem}")


def _expect_close(w: Wire, timeout: float) -> float:
    """Wait for the server to close (EOF or reset); any reply meanwhile is nonsense."""
    end = time.monotonic() + timeout
    while w.eof is None:
        if w.replies:
            raise Verdict("nonsense", f"unpredicted reply {w.replies[0].name} before the close")
        if time.monotonic() > end:
            raise Verdict("hang", f"the server did not close within {timeout:g} s")
        w._drain(0.05)
    if w.replies:
        raise Verdict("nonsense", f"unpredicted reply {w.replies[0].name} before the close")
    return time.monotonic() - w.started


# --- cases ------------------------------------------------------------------------------

Builder = Callable[[Model], bytes]


@dataclass
class Case:
    """One attack: set up a connection, send ``groups`` (each built from the model's state
    when it is sent, its replies read before the next), a probe, then end it."""

    family: str
    index: int
    variant: str
    hello: bool = True  # say HELLO with the right token first
    sessions: tuple[int, ...] = ()  # controllers opened after HELLO, each stepped once
    groups: list[Builder] = field(default_factory=list)
    pace: float = 0.0  # [s] between single bytes of the groups (slowloris)
    chunk: int = 0  # send the groups in pieces of this many bytes (0: whole)
    probe: bool = True  # after the groups, one valid request (STEP, OPEN or HELLO)
    ending: str = "close"  # close | rst | half | silence
    concurrent: bool = False  # runs beside other cases of its batch (waits for deadlines)
    read: bool = True  # read the replies to the groups (False: end it before they come)
    recv_pause: float = 0.0  # [s] a slow reader: this long before each read of <= 64 KiB


@dataclass
class Outcome:
    family: str
    index: int
    variant: str
    kind: str
    detail: str
    seconds: float


def fr(kind: int, rid: int, count: int, *body: bytes) -> bytes:
    return wire.frame(kind, rid, count, *body)


def ids_frame(kind: int, rid: int, ids: Sequence[int]) -> bytes:
    return fr(kind, rid, len(ids), wire.ids_body(np.asarray(ids, dtype=np.int64)))


def step_frame(model: Model, rid: int, ids: Sequence[int], u: np.ndarray | None = None) -> bytes:
    """A STEP of ``ids`` with each session's next table inputs (or ``u``)."""
    if u is None:
        u = np.array([model.next_u(s) for s in ids]).reshape(len(ids), model.lim.n_inputs)
    return fr(MessageType.STEP, rid, len(ids), wire.step_body(list(ids), u))


def probe_frame(model: Model, rid: int = 0xBEEF) -> bytes:
    if not model.hello:
        return fr(MessageType.HELLO, rid, 0, model.ctx.token)
    ids = model.ids()
    if ids:
        return step_frame(model, rid, ids)
    return ids_frame(MessageType.OPEN, rid, [0])


def _rid(rng: np.random.Generator) -> int:
    return int(rng.integers(1, 2**32 - 1))


def _valid_frame(model: Model, rng: np.random.Generator, rid: int) -> bytes:
    """A valid request for the model's state (STEP / RESET of its sessions, OPEN, HELLO)."""
    ids = model.ids()
    choice = int(rng.integers(0, 4))
    if ids and choice == 0:
        return step_frame(model, rid, ids)
    if ids and choice == 1:
        return ids_frame(MessageType.RESET, rid, ids[: int(rng.integers(1, len(ids) + 1))])
    if choice == 2 and len(model.slots) < model.lim.quota:
        return ids_frame(MessageType.OPEN, rid, [int(rng.integers(0, model.lim.n_controllers))])
    return fr(MessageType.HELLO, rid, 0, model.ctx.token) if model.hello else probe_frame(model)


def _invalid_frame(model: Model, rng: np.random.Generator, rid: int) -> bytes:
    """One frame the server must refuse (in sync: length prefix right)."""
    lim, ids = model.lim, model.ids() or [0x7FFF0001]
    n = lim.n_inputs
    kind = int(rng.integers(0, 9))
    if kind == 0:  # NaN / inf in one row
        u = np.array([model.next_u(s) if model._slot(s) else np.zeros(n) for s in ids])
        u[int(rng.integers(0, len(ids))), int(rng.integers(0, n))] = rng.choice(
            [np.nan, np.inf, -np.inf]
        )
        return fr(MessageType.STEP, rid, len(ids), wire.step_body(ids, u))
    if kind == 1:  # wrong width
        w = int(rng.choice([0, n - 1, n + 1, 2 * n]))
        return fr(MessageType.STEP, rid, len(ids), wire.step_body(ids, np.zeros((len(ids), w))))
    if kind == 2:  # unknown session
        return ids_frame(MessageType.RESET, rid, [*ids, 0x80000000 + int(rng.integers(0, 2**30))])
    if kind == 3:  # duplicate
        return ids_frame(MessageType.RESET, rid, [ids[0], ids[0]])
    if kind == 4:  # bad controller
        return ids_frame(MessageType.OPEN, rid, [lim.n_controllers + int(rng.integers(0, 9))])
    if kind == 5:  # count against body
        return fr(MessageType.CLOSE, rid, len(ids) + 1, wire.ids_body(ids))
    if kind == 6:  # unknown type
        return fr(int(rng.choice([0x00, 0x06, 0x42, 0x81, 0x84, 0xFE, 0xFF])), rid, 0)
    if kind == 7:  # bad magic
        return wire.LENGTH.pack(12) + b"XY" + bytes([1, 4]) + struct.pack("<II", rid, 0)
    return wire.LENGTH.pack(3) + b"TZ\x01"  # shorter than a header


def _mutate_header(frame: bytes, rng: np.random.Generator, lim: Limits) -> tuple[str, bytes]:
    """One header field of a valid ``frame`` changed."""
    data = bytearray(frame)
    size = len(frame) - 4
    field_ = str(rng.choice(["magic", "version", "type", "count", "length"]))
    if field_ == "magic":
        data[4:6] = bytes(rng.integers(0, 256, 2, dtype=np.uint8)) if rng.random() < 0.7 else b"ZT"
        if bytes(data[4:6]) == wire.MAGIC:
            data[4:6] = b"TY"
        return "magic", bytes(data)
    if field_ == "version":
        data[6] = int(rng.choice([0, 2, 3, 0x7F, 0x80, 0xFF]))
        return f"version {data[6]}", bytes(data)
    if field_ == "type":
        data[7] = int(rng.choice([0x00, 0x06, 0x07, 0x10, 0x41, 0x81, 0x82, 0x84, 0xFE, 0xFF]))
        return f"type 0x{data[7]:02x}", bytes(data)
    if field_ == "count":
        (count,) = struct.unpack_from("<I", data, 12)
        new = int(rng.choice([0, count + 1, max(0, count - 1), 2 * count + 2, 2**32 - 1, 2**31]))
        if new == count:
            new = count + 1
        struct.pack_into("<I", data, 12, new)
        return f"count {count}->{new}", bytes(data)
    how = str(rng.choice(["smaller", "larger", "zero", "negative", "huge"]))
    new = {
        "smaller": max(0, size - int(rng.integers(1, size + 1))),
        "larger": size + int(rng.integers(1, 64)),
        "zero": 0,
        "negative": 2**32 - int(rng.integers(1, 1000)),  # an int32 length < 0
        "huge": int(rng.integers(lim.max_message_bytes + 1, 2**32)),
    }[how]
    struct.pack_into("<I", data, 0, new)
    return f"length {size}->{new} ({how})", bytes(data)


def _setup_rng(seed: int, family: str, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, FAMILY_NAMES.index(family), index])


def gen_random_bytes(rng: np.random.Generator, i: int) -> Case:
    variant = ("raw before HELLO", "raw after HELLO", "framed garbage", "garbage after header")[
        i % 4
    ]
    raw = bytes(rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8))
    if variant.startswith("raw"):
        return Case(
            "random_bytes", i, variant, hello="after" in variant, sessions=(0,),
            groups=[lambda m: raw], chunk=int(rng.choice([0, 1, 7, 100])),
        )  # fmt: skip
    n = int(rng.integers(1, 8))
    pieces = [
        bytes(rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8)) for _ in range(n)
    ]
    if variant == "framed garbage":
        data = b"".join(wire.LENGTH.pack(len(p)) + p for p in pieces)
    else:
        heads = [
            struct.pack("<2sB", wire.MAGIC, 1) + bytes(rng.integers(0, 256, 9, dtype=np.uint8))
            for _ in pieces
        ]
        data = b"".join(
            wire.LENGTH.pack(12 + len(p)) + h + p for h, p in zip(heads, pieces, strict=True)
        )
    hello = bool(rng.random() < 0.8)
    return Case("random_bytes", i, variant + (" after HELLO" if hello else ""), hello=hello,
                sessions=(1,) if hello else (), groups=[lambda m: data])  # fmt: skip


def gen_header_fields(rng: np.random.Generator, i: int) -> Case:
    rid = _rid(rng)
    seed = int(rng.integers(0, 2**32))
    described: list[str] = []

    def build(m: Model) -> bytes:
        r = np.random.default_rng(seed)
        base = _valid_frame(m, r, rid)
        what, data = _mutate_header(base, r, m.lim)
        described.append(what)
        return data

    ending = str(rng.choice(["close", "half", "rst"]))
    case = Case("header_fields", i, "", sessions=(0, 1), groups=[build], ending=ending)
    case.variant = f"seed {seed}"  # the mutation is named once built (see run_case)
    case.described = described  # type: ignore[attr-defined]
    return case


def gen_truncated(rng: np.random.Generator, i: int, silence: bool) -> Case:
    hello = bool(rng.random() < 0.5)
    cut_seed = int(rng.integers(0, 2**32))
    n_before = int(rng.integers(0, 3))
    family = "truncated_silence" if silence else "truncated_close"

    def build(m: Model) -> bytes:
        r = np.random.default_rng(cut_seed)
        head = b"".join(_valid_frame(m, r, 100 + k) for k in range(n_before)) if m.hello else b""
        last = _valid_frame(m, r, 200) if m.hello else fr(MessageType.HELLO, 200, 0, m.ctx.token)
        return head + last[: int(r.integers(1, len(last)))]

    variant = f"{'after' if hello else 'before'} HELLO, {n_before} whole frames first"
    ending = "silence" if silence else str(rng.choice(["close", "rst", "half"]))
    return Case(
        family, i, variant, hello=hello, sessions=(0,) if hello and rng.random() < 0.5 else (),
        groups=[build], probe=False, ending=ending, concurrent=silence,
    )  # fmt: skip


def gen_oversized(rng: np.random.Generator, i: int) -> Case:
    variant = ("just over", "over, sent whole", "2^31", "2^32-1", "exactly the limit")[i % 5]
    rid, extra = _rid(rng), int(rng.integers(1, 4000))

    def build(m: Model) -> bytes:
        limit = m.lim.max_message_bytes
        head = struct.pack("<2sBBII", wire.MAGIC, 1, MessageType.OPEN, rid, 1)
        if variant == "exactly the limit":  # a legal size: an OPEN of many sessions
            k = (limit - 12) // 4
            return ids_frame(MessageType.OPEN, rid, [0] * k)
        size = {"just over": limit + 1, "over, sent whole": limit + extra, "2^31": 2**31}.get(
            variant, 2**32 - 1
        )
        body = bytes(size - 12) if size - 12 <= 2 * limit else bytes(extra)
        return wire.LENGTH.pack(size) + head + body

    whole = variant in ("just over", "over, sent whole", "exactly the limit")
    return Case("oversized", i, variant, sessions=(0,), groups=[build], probe=whole,
                ending="close" if whole else str(rng.choice(["close", "rst"])))  # fmt: skip


_SPECIAL = {
    "NaN": np.nan,
    "signalling NaN": struct.unpack("<d", struct.pack("<Q", 0x7FF0000000000001))[0],
    "negative NaN": struct.unpack("<d", struct.pack("<Q", 0xFFF8000000000000))[0],
    "+inf": np.inf,
    "-inf": -np.inf,
    "smallest subnormal": 5e-324,
    "subnormal": 2.2e-310,
    "-subnormal": -1e-320,
    "-0.0": -0.0,
    "huge": 1e308,
    "-huge": -1.7976931348623157e308,
    "largest": np.finfo(float).max,
    "tiny normal": np.finfo(float).tiny,
    "1e200": 1e200,
    "-3": -3.0,
    "1e6": 1e6,
}


def gen_step_floats(rng: np.random.Generator, i: int) -> Case:
    names = list(_SPECIAL)
    n_sessions = int(rng.integers(1, 4))
    plan = []
    for _ in range(int(rng.integers(1, 4))):
        name = names[int(rng.integers(0, len(names)))] if i >= len(names) else names[i]
        plan.append((name, int(rng.integers(0, n_sessions)), float(rng.random())))
    seed = int(rng.integers(0, 2**32))

    def group(k: int) -> Builder:
        name, row, share = plan[k]

        def build(m: Model) -> bytes:
            ids = m.ids()
            u = np.array([m.next_u(s) for s in ids])
            r = np.random.default_rng([seed, k])
            cols = r.random(m.lim.n_inputs) < share
            cols[int(r.integers(0, m.lim.n_inputs))] = True
            u[row, cols] = _SPECIAL[name]
            return step_frame(m, 300 + k, ids, u)

        return build

    variant = ", ".join(f"{name} in row {row}" for name, row, _ in plan)
    sessions = tuple(int(c) for c in rng.integers(0, 2, n_sessions))
    return Case("step_floats", i, variant, sessions=sessions,
                groups=[group(k) for k in range(len(plan))])  # fmt: skip


def gen_session_ids(rng: np.random.Generator, i: int) -> Case:
    variant = ("never opened", "closed", "another connection's", "valid and unknown", "twice")[
        i % 5
    ]
    kind = int(rng.choice([MessageType.STEP, MessageType.RESET, MessageType.CLOSE]))
    never = int(rng.choice([0, 2**32 - 1, 0x80000000 + int(rng.integers(0, 2**30))]))
    rid, pick = _rid(rng), int(rng.integers(0, 2))

    def request(m: Model, ids: list[int]) -> bytes:
        if kind == MessageType.STEP:
            u = np.array([m.next_u(s) if m._slot(s) else m.ctx.ref.table[0, 0] for s in ids])
            return step_frame(m, rid, ids, u.reshape(len(ids), m.lim.n_inputs))
        return ids_frame(kind, rid, ids)

    def build(m: Model) -> bytes:
        own = m.ids()
        if variant == "never opened":
            return request(m, [never])
        if variant == "closed":
            return ids_frame(MessageType.CLOSE, rid - 1, own[-1:]) + request(m, own[-1:])
        if variant == "another connection's":
            return request(m, [m.ctx.victim_ids[pick]])
        if variant == "valid and unknown":
            return request(m, [*own[:1], never, *own[1:]])
        return request(m, [own[0], *own[1:], own[0]])

    return Case("session_ids", i, f"{variant} in {MessageType(kind).name}", sessions=(0, 1),
                groups=[build], ending=str(rng.choice(["close", "rst"])))  # fmt: skip


def gen_hello(rng: np.random.Generator, i: int) -> Case:
    variants = (
        "wrong token", "token prefix", "token plus a byte", "empty token", "garbage token",
        "duplicate HELLO", "HELLO with a count", "wrong token after HELLO", "version 2 HELLO",
        "requests before HELLO",
    )  # fmt: skip
    variant = variants[i % len(variants)]
    rid = _rid(rng)
    garbage = bytes(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8))
    cut, count = float(rng.random()), int(rng.integers(1, 2**32))

    def build(m: Model) -> bytes:
        tok = m.ctx.token
        body = {
            "wrong token": tok[:-1] + bytes([tok[-1] ^ 1]),
            "token prefix": tok[: int(cut * len(tok))],
            "token plus a byte": tok + b"\0",
            "empty token": b"",
            "garbage token": garbage,
            "wrong token after HELLO": garbage,
        }.get(variant, tok)
        if variant == "HELLO with a count":
            return fr(MessageType.HELLO, rid, count, body)
        if variant == "version 2 HELLO":
            data = bytearray(fr(MessageType.HELLO, rid, 0, body))
            data[6] = 2
            return bytes(data)
        if variant == "requests before HELLO":
            return ids_frame(MessageType.OPEN, rid, [0]) + step_frame(
                m, rid + 1, [1], np.zeros((1, m.lim.n_inputs))
            )
        return fr(MessageType.HELLO, rid, 0, body)

    hello = variant in ("duplicate HELLO", "wrong token after HELLO", "HELLO with a count")
    return Case("hello", i, variant, hello=hello, sessions=(0,) if hello else (),
                groups=[build])  # fmt: skip


def gen_quota(rng: np.random.Generator, i: int) -> Case:
    sizes = [int(s) for s in rng.integers(1, 7, int(rng.integers(2, 6)))]
    if i % 3 == 0:
        sizes = [int(rng.integers(5, 4000))]  # one OPEN far beyond the quota
    closes = [bool(b) for b in rng.random(len(sizes)) < 0.3]

    def group(k: int) -> Builder:
        def build(m: Model) -> bytes:
            data = ids_frame(MessageType.OPEN, 400 + k, [k % m.lim.n_controllers] * sizes[k])
            if closes[k] and m.ids():
                data = ids_frame(MessageType.CLOSE, 500 + k, m.ids()[:1]) + data
            return data

        return build

    variant = "OPEN " + ", ".join(
        f"{'close 1 + ' if c else ''}{s}" for s, c in zip(sizes, closes, strict=True)
    )
    return Case("quota", i, variant, sessions=(0,), groups=[group(k) for k in range(len(sizes))])


def gen_flood(rng: np.random.Generator, i: int) -> Case:
    n = int(rng.integers(20, 400))
    share = float(rng.choice([0.0, 0.3, 0.7, 1.0]))
    pre = i % 5 == 4
    seed = int(rng.integers(0, 2**32))

    def build(m: Model) -> bytes:
        r = np.random.default_rng(seed)
        parts = []
        for k in range(n):
            rid = 1000 + k
            if pre:
                parts.append(ids_frame(MessageType.OPEN, rid, [0]))
            elif r.random() < share:
                parts.append(_invalid_frame(m, r, rid))
            else:
                ids = m.ids()
                parts.append(
                    step_frame(m, rid, ids)
                    if ids and r.random() < 0.8
                    else ids_frame(MessageType.RESET, rid, ids)
                )
            m.feed(parts[-1])  # later frames see the state the earlier ones leave
        return b"".join(parts)

    variant = f"{n} requests before HELLO" if pre else f"{n} requests, {share:.0%} invalid"
    return Case("flood", i, variant, hello=not pre, sessions=() if pre else (0, 1, 1),
                groups=[build], chunk=int(rng.choice([0, 0, 1000, 65536])))  # fmt: skip


def gen_interleaved(rng: np.random.Generator, i: int) -> Case:
    n_groups = int(rng.integers(5, 25))
    seeds = [int(s) for s in rng.integers(0, 2**32, n_groups)]
    sizes = [int(s) for s in rng.choice([1, 1, 1, 2, 3, 5], n_groups)]

    def group(k: int) -> Builder:
        def build(m: Model) -> bytes:
            r = np.random.default_rng(seeds[k])
            parts = []
            for j in range(sizes[k]):
                rid = 2000 + 10 * k + j
                make = _invalid_frame if r.random() < 0.5 else _valid_frame
                parts.append(make(m, r, rid))
                m.feed(parts[-1])
            return b"".join(parts)

        return build

    return Case("interleaved", i, f"{n_groups} groups of {sum(sizes)} requests",
                sessions=(0,), groups=[group(k) for k in range(n_groups)])  # fmt: skip


def gen_slowloris(rng: np.random.Generator, i: int) -> Case:
    hello = i % 2 == 1
    pace = float(rng.choice([0.02, 0.05, 0.1, 0.2]))
    controller = int(rng.integers(0, 2))

    def build(m: Model) -> bytes:
        if not m.hello:
            return fr(MessageType.HELLO, 77, 0, m.ctx.token)
        return ids_frame(MessageType.OPEN, 78, [controller % m.lim.n_controllers])

    variant = f"{'OPEN after' if hello else 'HELLO before'} HELLO, a byte every {pace:g} s"
    return Case("slowloris", i, variant, hello=hello, groups=[build], pace=pace,
                concurrent=True)  # fmt: skip


def gen_half_close(rng: np.random.Generator, i: int) -> Case:
    n = int(rng.integers(1, 40)) if i % 4 else int(rng.integers(1000, 3000))
    cut = bool(rng.random() < 0.3)
    seed = int(rng.integers(0, 2**32))
    hello = i % 5 != 3
    slow = i % 8 == 2  # a slow reader of many big replies: the server must not drop them
    if slow:
        n, cut, hello = int(rng.integers(HALF_CLOSE_HELLOS // 2, HALF_CLOSE_HELLOS)), False, True

    def build(m: Model) -> bytes:
        r = np.random.default_rng(seed)
        parts = []
        for k in range(n):
            if slow:
                parts.append(fr(MessageType.HELLO, 3000 + k, 0, m.ctx.token))
                continue
            make = _invalid_frame if r.random() < 0.3 else _valid_frame
            parts.append(make(m, r, 3000 + k) if m.hello else ids_frame(MessageType.OPEN, k, [0]))
            m.feed(parts[-1])
        data = b"".join(parts)
        return data[: len(data) - 3] if cut else data

    variant = f"{n} {'HELLOs read slowly' if slow else 'requests'}"
    variant += f"{', the last cut' if cut else ''}{'' if hello else ' before HELLO'}"
    return Case("half_close", i, variant, hello=hello, sessions=(0, 1) if hello else (),
                groups=[build], probe=False, ending="half", recv_pause=0.005 if slow else 0.0)  # fmt: skip


def gen_reset(rng: np.random.Generator, i: int) -> Case:
    when = ("at once", "mid-frame", "before reading replies", "with sessions open")[i % 4]
    n = int(rng.integers(1, 200))
    seed = int(rng.integers(0, 2**32))

    def build(m: Model) -> bytes:
        if when == "at once" or not m.hello:
            return b""
        r = np.random.default_rng(seed)
        data = b"".join(_valid_frame(m, r, 4000 + k) for k in range(n))
        return data[: int(r.integers(1, len(data)))] if when == "mid-frame" else data

    hello = when != "at once" or rng.random() < 0.5
    return Case("reset", i, f"RST {when}", hello=hello, sessions=(0, 1) if hello else (),
                groups=[build], probe=False, ending="rst", read=when == "mid-frame")  # fmt: skip


FAMILIES: dict[str, Callable[[np.random.Generator, int], Case]] = {
    "random_bytes": gen_random_bytes,
    "header_fields": gen_header_fields,
    "truncated_close": lambda rng, i: gen_truncated(rng, i, silence=False),
    "truncated_silence": lambda rng, i: gen_truncated(rng, i, silence=True),
    "oversized": gen_oversized,
    "step_floats": gen_step_floats,
    "session_ids": gen_session_ids,
    "hello": gen_hello,
    "quota": gen_quota,
    "flood": gen_flood,
    "interleaved": gen_interleaved,
    "slowloris": gen_slowloris,
    "half_close": gen_half_close,
    "reset": gen_reset,
}
FAMILY_NAMES = tuple(FAMILIES)
#: Cases per family of the default run (the slow families wait for deadlines, in parallel).
DEFAULT_CASES = {f: 100 for f in FAMILIES} | {"truncated_silence": 48, "slowloris": 32}


def make_cases(family: str, n: int, seed: int = 0) -> list[Case]:
    """The first ``n`` cases of ``family`` (the same on every run for a seed)."""
    return [FAMILIES[family](_setup_rng(seed, family, i), i) for i in range(n)]


# --- running a case ---------------------------------------------------------------------


def _run(case: Case, ctx: Context) -> tuple[str, str]:
    w = Wire(ctx)
    model = Model(ctx)
    w.lazy = bool(case.recv_pause)  # a slow reader lets the replies queue up
    stats = Counter()
    try:
        if case.hello:
            data = fr(MessageType.HELLO, 1, 0, ctx.token)
            w.send(data)
            _verify(ctx, w, model, model.feed(data), stats, False)
            if case.sessions:
                data = ids_frame(MessageType.OPEN, 2, list(case.sessions))
                w.send(data)
                _verify(ctx, w, model, model.feed(data), stats, True)
                data = step_frame(model, 3, model.ids())
                w.send(data)
                _verify(ctx, w, model, model.feed(data), stats, True)
        stats.clear()
        for g, build in enumerate(case.groups):
            shadow = _shadow(model)
            data = build(shadow)  # builders may feed the shadow to see their own effects
            sent = w.send(data, pace=case.pace, chunk=case.chunk)
            if case.ending == "half" and g == len(case.groups) - 1 and not case.probe:
                with contextlib.suppress(OSError):  # our FIN before the replies are read
                    w.sock.shutdown(socket.SHUT_WR)
                w.recv_pause = case.recv_pause  # (a slow reader from here on)
            hello = model.hello
            expects = model.feed(data)
            if not case.read:
                return "refused", f"{len(data)} bytes sent, then {case.ending} before any reply"
            _verify(ctx, w, model, expects, stats, hello)
            if not sent and not model.closed and not stats["deadline"]:
                raise Verdict("nonsense", "the server closed the connection while we sent")
            if model.closed:
                break
        if case.probe and not model.closed:
            data = probe_frame(model)
            w.send(data)
            hello = model.hello
            _verify(ctx, w, model, model.feed(data), stats, hello)
        return _end(case, ctx, w, model, stats)
    finally:
        w.close("rst" if case.ending == "rst" else "close")


def _shadow(model: Model) -> Model:
    """A copy of ``model`` for a builder to feed (the real one is fed what is sent)."""
    shadow = Model(model.ctx)
    shadow.buf, shadow.skip = bytearray(model.buf), model.skip
    shadow.hello, shadow.closed = model.hello, model.closed
    for s in model.slots:
        copy = _Slot(s.controller, s.id)
        copy.history = list(s.history)
        shadow.slots.append(copy)
    return shadow


def _end(case: Case, ctx: Context, w: Wire, model: Model, stats: Counter) -> tuple[str, str]:
    closed = model.closed or stats["deadline"]
    detail = f"{stats['answers']} answers, {stats['refusals']} refusals"
    if closed:
        kind = "refused"
        detail += ", closed by the server" + (" at the HELLO deadline" if stats["deadline"] else "")
    elif case.ending == "silence":
        lim = ctx.limits
        deadline = (
            lim.hello_timeout_s
            if not model.hello
            else lim.idle_timeout_s + min(1.0, lim.idle_timeout_s / 4)
        )
        end = time.monotonic() + deadline + DEADLINE_MARGIN_S
        msg = w.next(max(0.1, end - time.monotonic()))
        if not model.hello:
            if not _pre_hello_deadline(ctx, w, model.hello, msg):
                raise Verdict("nonsense", f"not the HELLO-deadline refusal: {msg and msg.name}")
            if msg is not None:
                _expect_close(w, DEADLINE_MARGIN_S)
        elif msg is not None:
            raise Verdict("nonsense", f"unpredicted {msg.name} to a silent connection")
        took = time.monotonic() - w.started
        kind, detail = "refused", detail + f", closed after {took:.2f} s of silence"
    elif case.ending == "half":
        with contextlib.suppress(OSError):
            w.sock.shutdown(socket.SHUT_WR)
        _expect_close(w, REPLY_TIMEOUT_S)
        kind = (
            "answered"
            if stats["answers"] and not stats["refusals"] and model.in_sync()
            else "refused"
        )
        detail += ", closed after our FIN"
    else:
        w._drain(0.005)
        if w.replies:
            raise Verdict("nonsense", f"unpredicted reply {w.replies[0].name}")
        if w.eof and case.ending != "rst":
            raise Verdict("nonsense", "closed by the server where the docs say it goes on")
        clean = stats["answers"] and not stats["refusals"] and model.in_sync()
        kind = "answered" if clean else "refused"
    return kind, detail


def run_case(case: Case, ctx: Context) -> Outcome:
    """One case against ``ctx.target``; its outcome (crash and traceback checked here for
    a case that runs alone, by :func:`run_cases` for a batch)."""
    start = time.perf_counter()
    try:
        kind, detail = _run(case, ctx)
    except Verdict as v:
        kind, detail = v.kind, v.detail
    except Exception as err:  # the fuzzer's own failure: not the server's, but never silent
        kind, detail = "nonsense", f"fuzzer error {err!r}"
    described = getattr(case, "described", None)
    variant = f"{case.variant}: {described[0]}" if described else case.variant
    return Outcome(case.family, case.index, variant, kind, detail, time.perf_counter() - start)


class Victim:
    """Another connection's two sessions, stepped every ``VICTIM_PERIOD_S`` throughout; every
    reply must be the controllers' own step. Its ids are what the cases attack."""

    def __init__(self, ctx: Context) -> None:
        from tmaze.serve import connect

        self.ctx = ctx
        self.client = connect(ctx.target.endpoint, token=ctx.token.decode(), timeout=5)
        self.ids = [int(s) for s in self.client.open_sessions([0, 1])]
        ctx.victim_ids = list(self.ids)
        self.problems: list[str] = []
        self.steps = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        table, t = self.ctx.ref.table, 0
        expected = [self.ctx.ref.outputs(c, list(table[c])) for c in (0, 1)]
        while not self._stop.wait(VICTIM_PERIOD_S):
            try:
                got = self.client.step(self.ids, table[:2, t])
                want = np.stack([expected[0][t], expected[1][t]])
                if not np.array_equal(got, want):
                    self.problems.append(f"victim step {t}: {got.tolist()} != {want.tolist()}")
                t += 1
                if t == T_TABLE:
                    self.client.reset_sessions(self.ids)
                    t = 0
                self.steps += 1
            except Exception as err:  # RemoteError, ServerGone
                self.problems.append(f"victim: {err}")
                return

    def take_problems(self) -> list[str]:
        out, self.problems = self.problems, []
        return out

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.client.close()


def control_check(ctx: Context, controller: int = 1) -> str | None:
    """A fresh client connects, says HELLO, opens a session and steps it 3 times within
    ``CONTROL_WITHIN_S``, the commands its controller's own; the problem, or None."""
    from tmaze.serve import connect

    start = time.perf_counter()
    table = ctx.ref.table[controller, :3]
    try:
        with connect(ctx.target.endpoint, token=ctx.token.decode(), timeout=CONTROL_WITHIN_S) as c:
            robot = c.open(controller)
            got = np.array([robot.step(u) for u in table])
            robot.close()
    except Exception as err:
        return f"control client: {err}"
    took = time.perf_counter() - start
    if not np.array_equal(got, ctx.ref.outputs(controller, list(table))):
        return f"control client's commands {got.tolist()} are not its controller's"
    if took > CONTROL_WITHIN_S:
        return f"control client took {took:.2f} s"
    return None


def _server_checks(ctx: Context, victim: Victim | None) -> tuple[str, str] | None:
    if not ctx.target.alive():
        return "crash", "the server died"
    problems = ctx.target.log_problems()
    if problems:
        return "traceback", " | ".join(problems)[:600]
    if victim is not None:
        hurt = victim.take_problems()
        if hurt:
            return "nonsense", " | ".join(hurt)[:600]
    return None


def _worse(outcome: Outcome, verdict: tuple[str, str]) -> None:
    rank = {
        k: i
        for i, k in enumerate(("refused", "answered", "nonsense", "hang", "traceback", "crash"))
    }
    if rank[verdict[0]] > rank[outcome.kind]:
        outcome.detail = f"{verdict[1]} (case: {outcome.kind}, {outcome.detail})"
        outcome.kind = verdict[0]


def run_cases(cases: Sequence[Case], ctx: Context, victim: Victim | None = None) -> list[Outcome]:
    """Run ``cases`` in batches of :data:`BATCH` (the concurrent ones side by side); after
    every case that runs alone the server must live and have logged no traceback, after
    every batch the victim must be unharmed and a control client served."""
    outcomes: list[Outcome] = []
    alone = [c for c in cases if not c.concurrent]
    together = [c for c in cases if c.concurrent]
    for start in range(0, len(alone), BATCH):
        batch = []
        for case in alone[start : start + BATCH]:
            outcome = run_case(case, ctx)
            verdict = _server_checks(ctx, victim)
            if verdict:
                _worse(outcome, verdict)
            batch.append(outcome)
            if outcome.kind == "crash":
                return outcomes + batch
        _after_batch(ctx, batch)
        outcomes += batch
    for start in range(0, len(together), 2 * WORKERS):
        chunk = together[start : start + 2 * WORKERS]
        with ThreadPoolExecutor(WORKERS) as pool:
            futures = [pool.submit(run_case, c, ctx) for c in chunk]
            controls = []
            while not all(f.done() for f in futures):  # the control client meanwhile
                controls.append(control_check(ctx))
                time.sleep(0.2)
            batch = [f.result() for f in futures]
        verdict = _server_checks(ctx, victim)
        if verdict:
            _worse(batch[-1], verdict)
        hurt = next((p for p in controls if p), None)
        if hurt:
            _worse(batch[-1], ("nonsense", f"during the batch: {hurt}"))
        _after_batch(ctx, batch)
        outcomes += batch
        if any(o.kind == "crash" for o in batch):
            break
    return outcomes


def _after_batch(ctx: Context, batch: list[Outcome]) -> None:
    if not batch:
        return
    problem = control_check(ctx)
    if problem:
        _worse(batch[-1], ("crash" if not ctx.target.alive() else "nonsense", problem))


# --- reporting --------------------------------------------------------------------------


def counts(outcomes: Sequence[Outcome]) -> dict[str, int]:
    found = Counter(o.kind for o in outcomes)
    return {k: found.get(k, 0) for k in KINDS}


def report(outcomes: Sequence[Outcome]) -> dict[str, Any]:
    """Print the counts per kind and per family and every case that is not clean."""
    per_family = {f: counts([o for o in outcomes if o.family == f]) for f in FAMILIES}
    total = counts(outcomes)
    width = max(len(f) for f in FAMILIES)
    print(f"{'family':{width}s} {'cases':>5s} " + " ".join(f"{k:>9s}" for k in KINDS))
    for f, c in per_family.items():
        if sum(c.values()):
            print(f"{f:{width}s} {sum(c.values()):5d} " + " ".join(f"{c[k]:9d}" for k in KINDS))
    print(f"{'total':{width}s} {len(outcomes):5d} " + " ".join(f"{total[k]:9d}" for k in KINDS))
    bad = [o for o in outcomes if o.kind not in CLEAN]
    for o in bad:
        print(f"  {o.kind:9s} {o.family} #{o.index} {o.variant}: {o.detail[:300]}")
    return {
        "cases": len(outcomes),
        "counts": total,
        "per_family": per_family,
        "not_clean": [asdict(o) for o in bad],
        "seconds_per_family": {f: round(WALL[f], 2) for f in FAMILIES if f in WALL},
    }


def fuzz(ctx: Context, families: Sequence[str], n_cases: dict[str, int], seed: int) -> list:
    """Every family's cases against ``ctx.target`` with a victim client throughout."""
    victim = Victim(ctx)
    outcomes: list[Outcome] = []
    try:
        for family in families:
            start = time.perf_counter()
            got = run_cases(make_cases(family, n_cases[family], seed), ctx, victim)
            WALL[family] = time.perf_counter() - start
            outcomes += got
            if any(o.kind == "crash" for o in got):
                break
    finally:
        victim.stop()
    return outcomes


WALL: dict[str, float] = {}  # [s] wall-clock time of each family's cases in the last fuzz()


def limits_of(endpoint: str, token: str) -> Limits:
    from tmaze.serve import connect

    with connect(endpoint, token=token, timeout=10) as c:
        d = c.info.details
        return Limits(
            c.n_controllers,
            c.n_inputs,
            int(d["max_sessions_per_connection"]),
            c.info.max_message_bytes,
            float(d["hello_timeout_s"]),
            float(d["idle_timeout_s"]),
        )


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of every case")
    parser.add_argument("--quick", action="store_true", help="one case per family")
    parser.add_argument("--cases", type=int, default=None, help="cases per family")
    parser.add_argument("--family", action="append", choices=FAMILY_NAMES, help="only these")
    parser.add_argument(
        "--output", type=Path, default=REPO / "benchmarks" / "fuzz_wire_results.json"
    )
    args = parser.parse_args(argv)
    families = args.family or list(FAMILY_NAMES)
    n_cases = {f: 1 if args.quick else DEFAULT_CASES[f] for f in FAMILIES}
    if args.cases is not None:
        n_cases = dict.fromkeys(FAMILIES, args.cases)
    os.environ["TMAZE_SERVE_TOKEN"] = TOKEN  # the server process requires it

    from threadpoolctl import threadpool_limits

    from benchmarks.realtime import served
    from tmaze.app import compose_config
    from tmaze.models.store import save_controllers
    from tmaze.protocol import train_controllers

    threadpool_limits(1)
    t0 = time.perf_counter()
    cfg = compose_config("paper", CELL)
    print("training two controllers in process")
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    ref = Reference(controllers, args.seed)
    with tempfile.TemporaryDirectory(prefix="tmaze-fuzz-wire-") as tmp:
        product = Path(tmp) / "controllers"
        save_controllers(controllers, cfg.model, product)
        out = Path(tmp) / "serve"
        try:
            with served(product, out, "batched", *SERVER_OVERRIDES) as (endpoint, stats):
                target = ProcessTarget(endpoint, out / "serve.log")
                ctx = Context(target, TOKEN.encode(), limits_of(endpoint, TOKEN), ref)
                print(f"fuzzing {endpoint} ({' '.join(SERVER_OVERRIDES)})")
                t1 = time.perf_counter()
                outcomes = fuzz(ctx, families, n_cases, args.seed)
                fuzz_s = time.perf_counter() - t1
                problems = target.log_problems()
            server_exit = "SIGTERM, exit 0"
        except RuntimeError as err:  # served(): the server exited with an error
            server_exit, stats, problems = str(err)[:2000], {}, []
    results: dict[str, Any] = {
        "command": ("python -m benchmarks.fuzz_wire " + " ".join(argv or sys.argv[1:])).strip(),
        "seed": args.seed,
        "server_overrides": list(SERVER_OVERRIDES),
        **report(outcomes),
        "fuzz_seconds": round(fuzz_s, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
        "server_exit": server_exit,
        "server_log_problems_at_stop": problems,
        "server_counters": {
            k: v
            for k, v in stats.items()
            if k.startswith(("error", "connections", "hello", "sessions", "requests"))
        },
    }
    print(f"{results['cases']} cases in {fuzz_s:.1f} s; server: {server_exit}")
    args.output.write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(f"written {args.output}")
    return results


if __name__ == "__main__":
    main()
