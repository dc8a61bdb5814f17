"""What the ``serve`` stage does, as plain functions (``pipelines/serve.py`` wires Hydra and
MLflow around them)."""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig

from tmaze.config import ServeConfig, to_object
from tmaze.models.store import load_controllers
from tmaze.products import ProductError, manifest_sha256
from tmaze.serve.engine import make_engine
from tmaze.serve.server import ControllerServer
from tmaze.serve.stats import ServerStats
from tmaze.stages import CONTROLLERS_DIR, Upstream, upstream_product

log = logging.getLogger(__name__)

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
ENDPOINT_FILE = "endpoint"
"""Written into the stage's output folder while it serves: the server's ``tcp://host:port``."""

_URI_SCHEMES = ("models:/", "runs:/")


def controllers_source(cfg: DictConfig) -> Upstream:
    """Where ``inputs.controllers`` points: a train run id, a ``models:/`` or ``runs:/``
    URI, a controllers folder, or (null) the latest train run matching the config.

    Raises
    ------
    ProductError
        Nothing to serve, or a URI without tracking.
    """
    spec = cfg.inputs.controllers
    if spec is not None and str(spec).startswith(_URI_SCHEMES):
        if not cfg.tracking.enabled:
            raise ProductError(
                f"inputs.controllers={spec}: an MLflow URI needs tracking on (tracking=sqlite)"
            )
        from tmaze import tracking

        path, recorded = tracking.download_model_product(str(spec), CONTROLLERS_DIR)
        return Upstream(path, recorded, str(spec))
    found = upstream_product(cfg, spec, "train", CONTROLLERS_DIR)
    if found is None:
        raise ProductError(
            "no controllers to serve: no finished train run matches this config's seed, env, "
            "robot, demonstrator, model and trainer; pass inputs.controllers=<train run id | "
            "models:/… URI | controllers folder>"
        )
    return found


def open_server(cfg: DictConfig, source: Upstream) -> ControllerServer:
    """Load and verify the controllers of ``source``, build the ``serve.engine`` session
    engine and bind the server's socket (``serve.host`` / ``serve.port``).

    The token is the value of the environment variable ``serve.token_env`` (none if unset).
    """
    settings = to_object(cfg.serve, ServeConfig)
    if source.expected_sha256 is None:  # a local folder: no record to hold it against
        log.warning("%s: no recorded sha256; checked against its own manifest only", source.source)
    controllers = load_controllers(source.path, source.expected_sha256)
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
            "source": source.source,
            "sha256": manifest_sha256(source.path),
            "names": [str(c.name) for c in controllers],
        }
    }
    server = ControllerServer(make_engine(controllers, settings.engine), settings, token, details)
    server.bind()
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
        "tmaze.serve.token_required": str(server.token_required).lower(),
    }


def serve_until_signal(
    server: ControllerServer,
    out: Path,
    report: Callable[[dict[str, float]], None] | None = None,
) -> tuple[ServerStats, str]:
    """Serve until SIGTERM or SIGINT (Ctrl-C), then stop cleanly.

    While serving, ``out/endpoint`` holds the server's address (for scripts that started it
    on port 0). Returns the final counters and the signal that stopped it (``""`` if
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
    endpoint_file.write_text(f"{server.endpoint}\n")
    try:
        stats = server.serve(report)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        endpoint_file.unlink(missing_ok=True)
    return stats, stopped_by[0] if stopped_by else ""
