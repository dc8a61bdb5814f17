"""The controller server's wire protocol, version 1 (specified in ``docs/serve.md``).

Transport: one TCP connection per client. Every message is a *frame*: a little-endian
``uint32`` byte count, then that many bytes of message. A message is a 12-byte header and a
body whose layout the header's type fixes::

    offset  size  field
    0       2     magic b"TZ"
    2       1     protocol version (1)
    3       1     type (MessageType)
    4       4     request id, uint32, chosen by the client and echoed by the reply
    8       4     count, uint32: how many sessions (or controllers) the body lists
    12      ...   body

All integers are little-endian ``uint32`` (error codes ``uint16``); vectors are little-endian
IEEE-754 ``float64``, row-major. A reply has its request's type with bit 0x80 set, or is an
``ERROR``. The server answers every request of a connection in order, so a client may send
several before reading (pipelining); the request id pairs them up.

This module only converts between bytes and numbers; it holds no socket and no state.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

PROTOCOL_VERSION = 1
MAGIC = b"TZ"
LENGTH = struct.Struct("<I")  # the frame's byte count
HEADER = struct.Struct("<2sBBII")  # magic, version, type, request id, count
REPLY_BIT = 0x80
NO_INDEX = 0xFFFFFFFF  # an error that concerns no single item of the request
_ERROR_HEAD = struct.Struct("<HI")  # code, item index
_HELLO_HEAD = struct.Struct("<IIIII")  # controllers, inputs, outputs, max message, max sessions
_WIDTH = struct.Struct("<I")
_IDS = np.dtype("<u4")
_FLOATS = np.dtype("<f8")
N_OUTPUTS = 2  # turn [deg], speed [d.u.]


class MessageType(IntEnum):
    """What a message asks for (a reply carries ``type | 0x80``)."""

    HELLO = 0x01  # body: the token, UTF-8 (may be empty); count 0
    OPEN = 0x02  # body: count x uint32 controller index -> reply: count x uint32 session id
    RESET = 0x03  # body: count x uint32 session id -> reply: empty body
    STEP = 0x04  # body: uint32 width, count x uint32 session id, count x width float64
    CLOSE = 0x05  # body: count x uint32 session id -> reply: empty body
    ERROR = 0xFF  # reply only: uint16 code, uint32 item index, UTF-8 message


class ErrorCode(IntEnum):
    """Why the server refused a request (the body of an ``ERROR`` reply)."""

    MALFORMED = 1  # header or body does not parse (short, bad magic, size against count)
    TOO_LARGE = 2  # the frame is longer than the server's max message size (it is skipped)
    VERSION = 3  # a protocol version this server does not speak
    UNAUTHORIZED = 4  # no HELLO yet, a wrong token, or no HELLO by the deadline (then closes)
    UNKNOWN_TYPE = 5
    UNKNOWN_SESSION = 6  # not open on this connection (never opened, closed, or expired)
    BAD_WIDTH = 7  # a sensor vector of the wrong length
    NOT_FINITE = 8  # NaN or inf in a sensor vector
    SESSION_LIMIT = 9  # the server, or this connection (its quota), holds its maximum of sessions
    BAD_CONTROLLER = 10  # a controller index the server does not have
    DUPLICATE_SESSION = 11  # one session listed twice in one request
    CONNECTION_LIMIT = 12  # no slot (or evicted before HELLO by a newcomer); the server closes
    INTERNAL = 13  # the server failed on a valid request (a bug; the server goes on)


class WireError(ValueError):
    """A request the server refuses: becomes an ``ERROR`` reply with this code.

    Attributes
    ----------
    code : ErrorCode
    index : int
        The offending item of the request (e.g. the row of a NaN vector), or ``NO_INDEX``.
    """

    def __init__(self, code: ErrorCode, message: str, index: int = NO_INDEX) -> None:
        super().__init__(message)
        self.code, self.index = code, index
        self._args = (code, message, index)

    def __reduce__(self) -> tuple:  # picklable with its fields, like every tmaze error
        return type(self), self._args


@dataclass(frozen=True)
class Message:
    """A decoded header with its (undecoded) body."""

    type: int
    request_id: int
    count: int
    body: bytes

    @property
    def name(self) -> str:
        """The type's name, e.g. ``"STEP"`` (or the number if unknown)."""
        kind = self.type if self.type == MessageType.ERROR else self.type & ~REPLY_BIT
        try:
            return MessageType(kind).name
        except ValueError:
            return f"type 0x{self.type:02x}"


def frame(msg_type: int, request_id: int, count: int, *parts: bytes) -> bytes:
    """One complete frame: length prefix, header, body ``parts`` concatenated."""
    size = HEADER.size + sum(len(p) for p in parts)
    head = HEADER.pack(MAGIC, PROTOCOL_VERSION, msg_type, request_id, count)
    return b"".join((LENGTH.pack(size), head, *parts))


def decode(data: bytes) -> Message:
    """Parse one message (a frame without its length prefix).

    Raises
    ------
    WireError
        ``MALFORMED`` (shorter than a header, wrong magic) or ``VERSION``.
    """
    if len(data) < HEADER.size:
        raise WireError(
            ErrorCode.MALFORMED, f"message of {len(data)} bytes; a header has {HEADER.size}"
        )
    magic, version, msg_type, request_id, count = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError(ErrorCode.MALFORMED, f"magic {magic!r}; expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise WireError(
            ErrorCode.VERSION, f"protocol version {version}; this server speaks {PROTOCOL_VERSION}"
        )
    return Message(msg_type, request_id, count, bytes(data[HEADER.size :]))


def peek_request_id(data: bytes) -> int:
    """The request id of a (possibly malformed) message, 0 if it is too short to hold one."""
    return int.from_bytes(data[4:8], "little") if len(data) >= 8 else 0


# --- bodies ------------------------------------------------------------------------------


def ids_body(ids: Any) -> bytes:
    """``uint32`` session ids or controller indices as bytes."""
    return np.ascontiguousarray(ids, dtype=_IDS).tobytes()


def read_ids(msg: Message) -> np.ndarray:
    """The ``count`` uint32 values that make up the body of OPEN / RESET / CLOSE (and of
    their replies), shape (count,)."""
    expected = 4 * msg.count
    if len(msg.body) != expected:
        raise WireError(
            ErrorCode.MALFORMED,
            f"{msg.name} lists {msg.count} ids in {len(msg.body)} bytes; expected {expected}",
        )
    return np.frombuffer(msg.body, dtype=_IDS).astype(np.int64)


def step_body(sessions: Any, u: np.ndarray) -> bytes:
    """STEP body: width, session ids, then the (count, width) sensor vectors."""
    u = np.ascontiguousarray(u, dtype=_FLOATS)
    return _WIDTH.pack(u.shape[1]) + ids_body(sessions) + u.tobytes()


def read_step(msg: Message) -> tuple[np.ndarray, np.ndarray]:
    """Session ids (count,) and sensor vectors (count, width) of a STEP request."""
    if len(msg.body) < _WIDTH.size:
        raise WireError(ErrorCode.MALFORMED, "STEP body lacks its width field")
    (width,) = _WIDTH.unpack_from(msg.body)
    n = msg.count
    expected = _WIDTH.size + 4 * n + 8 * n * width
    if len(msg.body) != expected:
        raise WireError(
            ErrorCode.MALFORMED,
            f"STEP of {n} sessions x {width} inputs has {len(msg.body)} body bytes; "
            f"expected {expected}",
        )
    ids = np.frombuffer(msg.body, dtype=_IDS, count=n, offset=_WIDTH.size).astype(np.int64)
    u = np.frombuffer(msg.body, dtype=_FLOATS, offset=_WIDTH.size + 4 * n).reshape(n, width)
    return ids, u


def commands_body(y: np.ndarray) -> bytes:
    """Reply to STEP: (count, 2) commands, turn [deg] and speed [d.u.], float64."""
    return np.ascontiguousarray(y, dtype=_FLOATS).tobytes()


def read_commands(msg: Message) -> np.ndarray:
    """The (count, 2) commands of a STEP reply."""
    expected = 8 * N_OUTPUTS * msg.count
    if len(msg.body) != expected:
        raise WireError(
            ErrorCode.MALFORMED, f"STEP reply has {len(msg.body)} bytes; expected {expected}"
        )
    return np.frombuffer(msg.body, dtype=_FLOATS).reshape(msg.count, N_OUTPUTS).copy()


def error_frame(request_id: int, code: ErrorCode, message: str, index: int = NO_INDEX) -> bytes:
    """An ERROR reply."""
    text = message.encode("utf-8", "replace")
    return frame(MessageType.ERROR, request_id, 0, _ERROR_HEAD.pack(int(code), index), text)


def read_error(msg: Message) -> tuple[int, int, str]:
    """(code, item index, message) of an ERROR reply."""
    if len(msg.body) < _ERROR_HEAD.size:
        return int(ErrorCode.MALFORMED), NO_INDEX, "ERROR reply without a code"
    code, index = _ERROR_HEAD.unpack_from(msg.body)
    return code, index, msg.body[_ERROR_HEAD.size :].decode("utf-8", "replace")


@dataclass(frozen=True)
class ServerInfo:
    """What the server tells a client in its HELLO reply.

    Attributes
    ----------
    n_controllers, n_inputs, n_outputs : int
        Controller indices are ``0 .. n_controllers - 1``; every STEP vector has ``n_inputs``
        values; every command ``n_outputs`` (2: turn [deg], speed [d.u.]).
    max_message_bytes, max_sessions : int
        The server's limits (a frame's byte count; sessions across all connections).
    details : dict
        The JSON part: ``controllers`` (source, sha256, names), ``engine``,
        ``idle_timeout_s``, ``hello_timeout_s``, ``max_sessions_per_connection``, ``server``
        and ``protocol``.
    """

    n_controllers: int
    n_inputs: int
    n_outputs: int
    max_message_bytes: int
    max_sessions: int
    details: dict

    def body(self) -> bytes:
        """Reply body: five uint32 then UTF-8 JSON of ``details``."""
        head = _HELLO_HEAD.pack(
            self.n_controllers,
            self.n_inputs,
            self.n_outputs,
            self.max_message_bytes,
            self.max_sessions,
        )
        return head + json.dumps(self.details, sort_keys=True).encode()

    @classmethod
    def read(cls, msg: Message) -> ServerInfo:
        """Parse a HELLO reply."""
        if len(msg.body) < _HELLO_HEAD.size:
            raise WireError(ErrorCode.MALFORMED, "HELLO reply shorter than its fixed fields")
        fixed = _HELLO_HEAD.unpack_from(msg.body)
        try:
            details = json.loads(msg.body[_HELLO_HEAD.size :].decode() or "{}")
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise WireError(ErrorCode.MALFORMED, f"HELLO reply details: {err}") from None
        return cls(*fixed, details=details)


def parse_endpoint(endpoint: str) -> tuple[str, int]:
    """``tcp://host:port`` or ``host:port`` (IPv6 in brackets) -> (host, port).

    Raises
    ------
    ValueError
        One line naming what is wrong.
    """
    text = str(endpoint).strip()
    if text.startswith("tcp://"):
        text = text[len("tcp://") :]
    elif "://" in text:
        raise ValueError(f"endpoint {endpoint!r}: only tcp:// is served")
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"endpoint {endpoint!r}: expected tcp://host:port with a port 1-65535")
    return host, int(port)


def format_endpoint(host: str, port: int) -> str:
    """(host, port) -> ``tcp://host:port`` (IPv6 hosts in brackets)."""
    return f"tcp://[{host}]:{port}" if ":" in host else f"tcp://{host}:{port}"
