"""What the ``serve`` stage does, as plain functions (``pipelines/serve.py`` wires Hydra and
MLflow around them)."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig

from tmaze.config import ServeConfig, to_object
from tmaze.errors import ConfigError
from tmaze.models.controller import Controller
from tmaze.models.graph import user_allowlist
from tmaze.models.store import load_controller_set
from tmaze.products import manifest_sha256
from tmaze.serve.engine import make_engine
from tmaze.serve.priority import set_realtime_priority
from tmaze.serve.server import ControllerServer, ListenError, listen
from tmaze.serve.stats import ServerStats

log = logging.getLogger(__name__)

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
ENDPOINT_FILE = "endpoint"
"""Written into the stage's output folder while it serves: the server's ``tcp://host:port``."""


@dataclass(frozen=True)
class ServedControllers:
    """The controllers a server holds, with where they came from and their manifest digest.

    ``reservoirs[i]`` is the index in the source's set of served controller ``i``."""

    controllers: list[Controller]
    source: str
    sha256: str
    reservoirs: list[int]


def load_served_controllers(
    path: Path, expected_sha256: str | None, cfg: DictConfig, source: str
) -> ServedControllers:
    """The serve stage's input loader (``stage_main(consumes=...)``): checksums verified
    against the digest MLflow recorded (or, for a local folder, its own manifest), the whole
    product checked and the controllers rebuilt; ``serve.reservoir`` chooses all of them,
    the best (lowest training ``nrmse_turn``) or one by index, served as controller 0.
    Unlike a table cell's, they are not fitted to the config's robot or
    ``protocol.reservoirs``: a server serves whatever it is given and says so in HELLO.
    Custom node classes come only from the user's ``model.allowed_modules``.

    Raises
    ------
    tmaze.errors.ConfigError
        ``serve.reservoir`` names no controller of the source (an index past its last, or
        ``best`` of controllers that record no training metrics).
    """
    found = load_controller_set(path, expected_sha256, allowed_modules=user_allowlist(cfg))
    choice = to_object(cfg.serve, ServeConfig).reservoir
    if choice == "all":
        reservoirs = list(range(len(found.controllers)))
    else:
        reservoirs = [found.select(choice, "serve.reservoir")]
        source = f"{source} (reservoir {reservoirs[0]})"
    return ServedControllers(
        [found.controllers[i] for i in reservoirs], source, manifest_sha256(path), reservoirs
    )


@dataclass
class Listening:
    """The ``serve`` stage's listening socket, opened before its MLflow run
    (:func:`listen_first`) and handed to the server with :meth:`take`."""

    listener: socket.socket | None

    def take(self) -> socket.socket:
        """The socket, now the caller's to close."""
        listener, self.listener = self.listener, None
        if listener is None:
            raise RuntimeError("the listening socket was taken or closed already")
        return listener

    def cancel(self) -> None:
        """Close the socket unless it was taken; idempotent."""
        if self.listener is not None:
            self.listener.close()
            self.listener = None


def listen_first(
    cfg: DictConfig, overrides: list[str], out: Path, cells: list[DictConfig] | None = None
) -> Listening:
    """The ``serve`` stage's prestart: listen on ``serve.host``:``serve.port`` before any
    run or folder exists, so a port that is taken or a host that is not this machine's is
    one config error (exit 2) rather than a FAILED run."""
    settings = to_object(cfg.serve, ServeConfig)
    try:
        return Listening(listen(settings.host, settings.port))
    except ListenError as err:
        if err.setting == "host":
            value, allowed = settings.host, "a host name or address of this machine"
        else:
            value, allowed = settings.port, "a free port (0 = any free one)"
        raise ConfigError(f"serve.{err.setting}", f"got {value!r}: {err}", allowed) from None


def open_server(
    cfg: DictConfig, served: ServedControllers, listening: Listening | None = None
) -> ControllerServer:
    """Build the ``serve.engine`` session engine over ``served`` and bind the server's
    socket (``serve.host`` / ``serve.port``), or take the one ``listening`` holds (from
    :func:`listen_first`).

    The token is the value of the environment variable ``serve.token_env`` (none if unset).
    """
    settings = to_object(cfg.serve, ServeConfig)
    token = os.environ.get(settings.token_env) or None
    if token is None and settings.host not in LOCAL_HOSTS:
        log.warning(
            "listening on %s without a token: anyone who reaches the port can drive the "
            "controllers (set %s)",
            settings.host,
            settings.token_env,
        )
    details = {
        "controllers": {
            "source": served.source,
            "sha256": served.sha256,
            "names": [str(c.name) for c in served.controllers],
            "reservoirs": served.reservoirs,
        }
    }
    engine = make_engine(served.controllers, settings.engine)
    server = ControllerServer(engine, settings, token, details)
    server.bind(listening.take() if listening is not None else None)
    return server


def server_tags(server: ControllerServer) -> dict[str, str]:
    """MLflow tags of a serve run: which controllers, where, how."""
    controllers = server.info.details["controllers"]
    return {
        "tmaze.controllers": controllers["source"],
        "tmaze.controllers_sha256": controllers["sha256"],
        "tmaze.serve.endpoint": str(server.endpoint),
        "tmaze.serve.engine": server.engine.name,
        "tmaze.serve.n_controllers": str(server.info.n_controllers),
        "tmaze.serve.reservoirs": ",".join(map(str, controllers.get("reservoirs", []))),
        "tmaze.serve.token_required": str(server.token_required).lower(),
        "tmaze.serve.realtime_priority": str(server.settings.realtime_priority),
    }


def serve_until_signal(
    server: ControllerServer,
    out: Path,
    report: Callable[[dict[str, float]], None] | None = None,
) -> tuple[ServerStats, str]:
    """Serve until SIGTERM or SIGINT (Ctrl-C), then stop cleanly.

    The calling thread runs the event loop, ``SCHED_FIFO`` if ``serve.realtime_priority``
    is set. While serving, ``out/endpoint`` holds the server's address (for scripts that
    started it on port 0). Returns the final counters and the signal that stopped it (``""`` if
    :meth:`ControllerServer.stop` was called otherwise).
    """
    stopped_by: list[str] = []

    def on_signal(signum: int, frame: object) -> None:
        stopped_by.append(signal.Signals(signum).name)
        server.stop()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    endpoint_file = Path(out) / ENDPOINT_FILE
    endpoint_file.parent.mkdir(parents=True, exist_ok=True)
    set_realtime_priority(server.settings.realtime_priority)
    endpoint_file.write_text(f"{server.endpoint}\n")
    try:
        stats = server.serve(report)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        endpoint_file.unlink(missing_ok=True)
    return stats, stopped_by[0] if stopped_by else ""
