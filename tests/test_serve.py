"""The controller server and its clients over real TCP sockets on localhost.

The fast tests run :class:`~tmaze.serve.server.ControllerServer` in a thread of the test
process (the same code ``pipelines.serve`` runs); the slow ones start the stages as
subprocesses, as a user would.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import compose_config
from tmaze.config import ConfigError, EnvConfig, RobotConfig, ServeConfig, to_object, validate
from tmaze.evaluate import evaluate_closed_loop
from tmaze.models.controller import Controller
from tmaze.serve import RemoteError, ServerGone, connect, wire
from tmaze.serve.engine import ENGINES, make_engine
from tmaze.serve.server import ControllerServer, ListenError
from tmaze.serve.stage import ServedControllers, listen_first, open_server
from tmaze.serve.stats import LatencyHistogram
from tmaze.serve.wire import ErrorCode, MessageType

SMALL = ["tracking=off", "demonstrator.n_demos=6", "model.nodes.reservoir.units=60"]


@pytest.fixture(scope="module")
def trained() -> tuple[list[Controller], np.ndarray]:
    """Two trained controllers of the shipped ``esn`` graph (60 units) and sensor sequences
    (6 episodes, 58 steps, 14 inputs) to feed them."""
    from tmaze.protocol import train_one

    cfg = compose_config("train", SMALL)
    first = train_one(cfg, 0)
    return [first.controller, train_one(cfg, 1).controller], first.demos.inputs


@pytest.fixture(scope="module")
def controllers(trained) -> list[Controller]:
    return trained[0]


@pytest.fixture(scope="module")
def sensors(trained) -> np.ndarray:
    return trained[1]


def settings(*overrides: str) -> ServeConfig:
    return to_object(compose_config("serve", ["serve.port=0", *overrides]).serve, ServeConfig)


class Served:
    """A server in a background thread; stopped at teardown."""

    def __init__(self, controllers, *overrides: str, token: str | None = None) -> None:
        details = {"controllers": {"source": "test", "sha256": "0" * 64, "names": ["a", "b"]}}
        config = settings(*overrides)
        engine = make_engine(controllers, config.engine)
        self.server = ControllerServer(engine, config, token, details)
        self.endpoint = self.server.bind()
        self.thread = threading.Thread(target=self.server.serve, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.server.stop()
        self.thread.join(10)
        assert not self.thread.is_alive()


@pytest.fixture
def serve(controllers) -> Iterator:
    started: list[Served] = []

    def start(*overrides: str, token: str | None = None) -> Served:
        started.append(Served(controllers, *overrides, token=token))
        return started[-1]

    yield start
    for s in started:
        if s.thread.is_alive():
            s.stop()


def wait_for(condition, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def reference_commands(controller: Controller, u: np.ndarray) -> np.ndarray:
    """reservoirpy's own Model.step on one robot's sequence (T, n_inputs) from x = 0."""
    controller.reset()
    return np.array([controller.step(x) for x in u])


class Raw:
    """A bare socket speaking the wire format, to send what a good client never would."""

    def __init__(self, endpoint: str, hello: bool = True) -> None:
        self.sock = socket.create_connection(wire.parse_endpoint(endpoint), timeout=5)
        if hello:
            assert self.request(MessageType.HELLO, 0).type == MessageType.HELLO | wire.REPLY_BIT

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def recv(self) -> wire.Message:
        (size,) = wire.LENGTH.unpack(self._exactly(4))
        return wire.decode(self._exactly(size))

    def _exactly(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.sock.recv(n - len(out))
            assert chunk, "server closed the connection"
            out += chunk
        return out

    def request(self, msg_type: int, count: int, *body: bytes, rid: int = 7) -> wire.Message:
        self.send(wire.frame(msg_type, rid, count, *body))
        return self.recv()

    def error(self) -> tuple[ErrorCode, int, str]:
        msg = self.recv()
        assert msg.type == MessageType.ERROR
        code, index, text = wire.read_error(msg)
        return ErrorCode(code), index, text


# --- wire format ------------------------------------------------------------------------


def test_step_message_round_trips_bit_for_bit() -> None:
    u = np.random.default_rng(0).random((3, 14))
    data = wire.frame(MessageType.STEP, 9, 3, wire.step_body([5, 6, 7], u))
    (size,) = wire.LENGTH.unpack_from(data)
    assert size == len(data) - 4 == 12 + 4 + 3 * 4 + 3 * 14 * 8
    msg = wire.decode(data[4:])
    assert (msg.type, msg.request_id, msg.count) == (MessageType.STEP, 9, 3)
    ids, got = wire.read_step(msg)
    assert ids.tolist() == [5, 6, 7] and np.array_equal(got, u)


@pytest.mark.parametrize(
    ("data", "code"),
    [
        (b"TZ\x01", ErrorCode.MALFORMED),  # shorter than a header
        (b"XX" + bytes(10), ErrorCode.MALFORMED),  # wrong magic
        (b"TZ\x02\x04" + bytes(8), ErrorCode.VERSION),
    ],
)
def test_decode_refuses_what_is_not_a_v1_message(data: bytes, code: ErrorCode) -> None:
    with pytest.raises(wire.WireError) as err:
        wire.decode(data)
    assert err.value.code == code


def test_a_step_body_that_does_not_match_its_count_is_malformed() -> None:
    body = wire.step_body([1, 2], np.zeros((2, 14)))
    msg = wire.decode(wire.frame(MessageType.STEP, 1, 3, body)[4:])  # says 3, holds 2
    with pytest.raises(wire.WireError, match="expected"):
        wire.read_step(msg)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("tcp://127.0.0.1:5757", ("127.0.0.1", 5757)),
        ("localhost:80", ("localhost", 80)),
        ("tcp://[::1]:9000", ("::1", 9000)),
    ],
)
def test_endpoints_parse(text: str, expected: tuple) -> None:
    assert wire.parse_endpoint(text) == expected
    assert wire.parse_endpoint(wire.format_endpoint(*expected)) == expected


@pytest.mark.parametrize("text", ["127.0.0.1", "tcp://host:0", "tcp://host:99999", "udp://h:1"])
def test_bad_endpoints_are_refused(text: str) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        wire.parse_endpoint(text)


def test_latency_percentiles_never_understate_and_stay_within_a_bin() -> None:
    hist = LatencyHistogram()
    values = np.random.default_rng(1).lognormal(np.log(3e-4), 0.5, 5000)
    for v in values:
        hist.add(float(v))
    for q in (50, 90, 99):
        true = np.percentile(values, q, method="inverted_cdf")
        assert true <= hist.percentile(q) <= true * 10 ** (1 / 50) * 1.0001
    assert hist.n == 5000 and hist.max == values.max()
    assert np.isclose(hist.mean(), values.mean())


# --- sessions ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ENGINES)
def test_interleaved_sessions_step_exactly_like_model_step(controllers, sensors, kind) -> None:
    """Each session's commands equal reservoirpy's Model.step on that robot alone, whatever
    subset of sessions is stepped with it, with either session engine."""
    engine = make_engine(controllers, kind)
    assert engine.name == kind
    plan = [0, 1, 0, 1]  # controller of each session; sessions 0 and 2 share a model
    handles = np.array([engine.open(c) for c in plan])
    T = 30
    t_of = np.zeros(len(plan), dtype=int)
    got: list[list[np.ndarray]] = [[] for _ in plan]
    rng = np.random.default_rng(4)
    while t_of.min() < T:
        chosen = np.flatnonzero((rng.random(len(plan)) < 0.6) & (t_of < T))
        if chosen.size == 0:
            continue
        u = sensors[chosen, t_of[chosen]]
        for j, y in zip(chosen, engine.step(handles[chosen], u), strict=True):
            got[j].append(y)
        t_of[chosen] += 1
    for j, c in enumerate(plan):
        assert np.array_equal(np.array(got[j]), reference_commands(controllers[c], sensors[j, :T]))
    engine.reset(handles[2])
    again = np.stack([engine.step(handles[[2]], sensors[2, t : t + 1])[0] for t in range(T)])
    assert np.array_equal(again, np.array(got[2]))
    engine.close(handles[0])
    assert len(engine) == 3


# --- remote closed loop == in process ---------------------------------------------------


@pytest.mark.parametrize("kind", ENGINES)
def test_remote_closed_loop_equals_both_in_process_engines(serve, controllers, kind) -> None:
    cfg = compose_config("evaluate", SMALL)
    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    served = serve(f"serve.engine={kind}")
    assert served.server.engine.name == kind
    args = (env, robot, 0.05, 6, 3)
    with connect(served.endpoint) as server:
        remote = evaluate_closed_loop(server.controllers(), *args, engine="remote", progress=False)
        again = evaluate_closed_loop(server.controllers(), *args, engine="remote", progress=False)
    reference = evaluate_closed_loop(controllers, *args, engine="reference", progress=False)
    batched = evaluate_closed_loop(controllers, *args, engine="batched", progress=False)
    for key, value in vars(remote).items():
        nan = isinstance(value, np.ndarray) and value.dtype.kind == "f"  # steps_to_goal: NaN
        for other in (reference, batched, again):
            assert np.array_equal(value, getattr(other, key), equal_nan=nan), key
    assert served.server.stats.step_requests == 2 * remote.inputs.shape[1]  # 1 message/step
    assert served.server.stats.sessions_opened == 12  # reset re-used the sessions


@pytest.mark.parametrize("busy_poll_s", [0.0, 0.001], ids=["sleeping", "polling"])
def test_one_robot_session_matches_its_controller(serve, controllers, sensors, busy_poll_s):
    served = serve(f"serve.busy_poll_s={busy_poll_s}")
    with connect(served.endpoint, busy_poll_s=busy_poll_s) as server:
        assert (server.n_controllers, server.n_inputs) == (2, 14)
        robot = server.open(controller=1)
        first = np.array([robot.step(u) for u in sensors[0, :20]])
        robot.reset()
        second = np.array([robot.step(u) for u in sensors[0, :20]])
        robot.close()
        with pytest.raises(RemoteError) as err:
            robot.step(sensors[0, 0])
    assert err.value.code == ErrorCode.UNKNOWN_SESSION
    expected = reference_commands(controllers[1], sensors[0, :20])
    assert np.array_equal(first, expected) and np.array_equal(second, expected)


def test_remote_engine_refuses_local_controllers(controllers) -> None:
    cfg = compose_config("evaluate", SMALL)
    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    with pytest.raises(TypeError, match=r"evaluator\.engine=remote"):
        evaluate_closed_loop(controllers, env, robot, 0.01, 2, 0, engine="remote")


def test_a_server_that_cannot_listen_says_where_in_one_line(controllers) -> None:
    """A host that does not resolve was a bare socket.gaierror; a taken port says the same."""
    engine = make_engine(controllers, "batched")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for host, at, setting in (
            ("256.1.1.1", "256.1.1.1:0", "host"),
            ("127.0.0.1", f"127.0.0.1:{port}", "port"),
        ):
            config = settings(f"serve.host={host}", f"serve.port={0 if '256' in host else port}")
            server = ControllerServer(engine, config, None, {"controllers": {}})
            with pytest.raises(ListenError, match=f"^cannot listen on {at}: ") as err:
                server.bind()
            assert "\n" not in str(err.value) and err.value.setting == setting
            assert pickle.loads(pickle.dumps(err.value)).setting == setting  # from a sweep job


def test_serve_listens_before_its_run_opens_and_a_taken_port_is_a_config_error(
    controllers,
) -> None:
    """serve's prestart: the socket is bound before any run or folder exists, so a taken
    port (or a host that is not this machine's) is one config error naming the key, exit 2;
    the server then takes that very socket."""
    served = ServedControllers(controllers, "test", "0" * 64, [0, 1])
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg = compose_config("serve", ["inputs.controllers=unused", f"serve.port={port}"])
        with pytest.raises(ConfigError, match=rf"^serve\.port: got {port}: cannot listen on"):
            listen_first(cfg, [], Path("unused"))
    cfg = compose_config("serve", ["inputs.controllers=unused", "serve.host=256.1.1.1"])
    with pytest.raises(ConfigError, match=r"^serve\.host: got '256\.1\.1\.1': cannot listen"):
        listen_first(cfg, [], Path("unused"))
    cfg = compose_config("serve", ["inputs.controllers=unused", "serve.port=0"])
    listening = listen_first(cfg, [], Path("unused"))
    port = listening.listener.getsockname()[1]
    server = open_server(cfg, served, listening)
    assert listening.listener is None  # the server's now: cancel() leaves it open
    listening.cancel()
    assert server.endpoint == f"tcp://127.0.0.1:{port}"
    thread = threading.Thread(target=server.serve)
    thread.start()
    try:
        client = connect(server.endpoint)  # the socket listen_first bound serves
        assert client.controllers() and client.close() is None
    finally:
        server.stop()
        thread.join(timeout=30)
    dropped = listen_first(cfg, [], Path("unused"))
    port = dropped.listener.getsockname()[1]
    dropped.cancel()  # e.g. the store failed: the port is free again
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5).close()


@pytest.mark.slow
def test_the_serve_stage_refuses_a_taken_port_with_no_run_and_no_folder(
    controllers, tmp_path
) -> None:
    from tmaze.models.store import save_controllers

    save_controllers(controllers, compose_config("train", SMALL).model, tmp_path / "c")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = stage_process(
            tmp_path,
            "serve",
            f"inputs.controllers={tmp_path / 'c'}",
            f"serve.port={port}",
            out=tmp_path / "out",
        )
    assert proc.returncode == 2, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"config error: serve.port: got {port}: cannot listen on"), last
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / "mlruns").exists() or not _runs_in(tmp_path / "mlruns")


def _runs_in(store: Path) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{store / 'mlflow.db'}")
    return client.search_runs([e.experiment_id for e in client.search_experiments()])


def test_a_remote_evaluate_checks_its_server_before_the_run_opens(serve) -> None:
    """evaluate's prestart: no server at the endpoint is a config error naming
    evaluator.endpoint, a server whose controllers do not fit is an input error (both exit 2
    with no run and no folder); it used to be a traceback and a FAILED run."""
    from tmaze.products import ProductError
    from tmaze.stages import connect_remote

    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        nobody = f"tcp://127.0.0.1:{free.getsockname()[1]}"
    cfg = compose_config(
        "evaluate", [*SMALL, "evaluator.engine=remote", f"evaluator.endpoint={nobody}"]
    )
    with pytest.raises(ConfigError, match=r"^evaluator\.endpoint: got .*cannot connect"):
        connect_remote(cfg, [], Path("unused"))
    served = serve()
    cfg = compose_config(
        "evaluate", [*SMALL, "evaluator.engine=remote", f"evaluator.endpoint={served.endpoint}"]
    )
    with pytest.raises(ProductError, match=r"2 controllers; protocol\.reservoirs is 10"):
        connect_remote(cfg, [], Path("unused"))
    assert wait_for(lambda: served.server.n_connections == 0)  # closed after the refusal
    fits = compose_config(
        "evaluate",
        [
            *SMALL,
            "protocol.reservoirs=2",
            "evaluator.engine=remote",
            f"evaluator.endpoint={served.endpoint}",
        ],
    )
    started = connect_remote(fits, [], Path("unused"))
    assert len(started.controllers) == 2
    started.cancel()
    assert connect_remote(compose_config("evaluate", SMALL), [], Path("unused")).server is None


def test_the_standard_library_client_in_the_docs_drives_a_robot(serve, controllers, sensors):
    """docs/serve.md's ~30-line client (struct + socket only) agrees with the spec."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "serve.md").read_text()
    block = next(b for b in text.split("```python")[1:] if "def drive(" in b).split("```")[0]
    namespace: dict = {}
    exec(compile(block, "docs/serve.md", "exec"), namespace)
    served = serve()
    host, port = wire.parse_endpoint(served.endpoint)
    commands = namespace["drive"](host, port, sensors[0, :10], controller=1)
    assert np.array_equal(np.array(commands), reference_commands(controllers[1], sensors[0, :10]))


# --- bad requests: an error reply, the session and the server go on ---------------------


def stepped_after_fault(served: Served, sensors: np.ndarray, fault) -> tuple:
    """Step a session of controller 0 through ``sensors`` (T, n) with
    ``fault(client, session)`` (which must raise RemoteError) between steps 5 and 6; return
    its commands (T, 2) and the error."""
    with connect(served.endpoint) as server:
        robot = server.open(0)
        out = []
        for t, u in enumerate(sensors):
            if t == 5:
                with pytest.raises(RemoteError) as err:
                    fault(server, robot)
                assert not server.closed
            out.append(robot.step(u))
    return np.array(out), err.value


@pytest.mark.parametrize(
    ("fault", "code", "index"),
    [
        (lambda c, r: c.step([r.id], np.full((1, 14), np.nan)), ErrorCode.NOT_FINITE, 0),
        (lambda c, r: c.step([r.id], np.zeros((1, 13))), ErrorCode.BAD_WIDTH, None),
        (lambda c, r: c.step([r.id, r.id], np.zeros((2, 14))), ErrorCode.DUPLICATE_SESSION, 1),
        (lambda c, r: c.step([r.id, 999], np.zeros((2, 14))), ErrorCode.UNKNOWN_SESSION, 1),
        (lambda c, r: c.open_sessions([0, 7]), ErrorCode.BAD_CONTROLLER, 1),
    ],
    ids=["nan", "wrong-width", "duplicate", "unknown-session", "bad-controller"],
)
def test_a_refused_request_changes_no_state(serve, controllers, sensors, fault, code, index):
    """The error names the item; the session's state is as if the request never came."""
    served = serve()
    got, err = stepped_after_fault(served, sensors[0, :12], fault)
    assert err.code == code and err.index == index
    assert np.array_equal(got, reference_commands(controllers[0], sensors[0, :12]))
    assert served.server.stats.errors[code.name.lower()] == 1


def test_a_nan_in_one_robot_steps_no_robot_of_the_request(serve, controllers, sensors) -> None:
    served = serve()
    with connect(served.endpoint) as server:
        ids = server.open_sessions([0, 1])
        bad = sensors[:2, 0].copy()
        bad[1, 3] = np.inf
        with pytest.raises(RemoteError, match="item 1") as err:
            server.step(ids, bad)
        assert err.value.index == 1
        got = np.stack([server.step(ids, sensors[:2, t]) for t in range(10)], axis=1)
    for j in range(2):
        assert np.array_equal(got[j], reference_commands(controllers[j], sensors[j, :10]))


def test_malformed_and_oversized_messages_get_errors_and_the_stream_goes_on(
    serve, controllers, sensors
) -> None:
    """Garbage between a session's steps gets error replies; the session steps on exactly
    as if it had never come, and the connection takes new requests."""
    served = serve("serve.max_message_bytes=4096")
    raw = Raw(served.endpoint)
    (robot,) = wire.read_ids(raw.request(MessageType.OPEN, 1, wire.ids_body([0]), rid=2))
    u = sensors[0, :8]

    def step(t: int) -> np.ndarray:
        reply = raw.request(MessageType.STEP, 1, wire.step_body([robot], u[t : t + 1]), rid=50 + t)
        return wire.read_commands(reply)[0]

    commands = [step(t) for t in range(4)]
    raw.send(wire.LENGTH.pack(12) + b"XX" + bytes(10))  # bad magic
    assert raw.error()[0] == ErrorCode.MALFORMED
    raw.send(wire.LENGTH.pack(5) + b"hello")  # shorter than a header
    assert raw.error()[0] == ErrorCode.MALFORMED
    raw.send(wire.frame(MessageType.STEP, 3, 2, wire.step_body([1], np.zeros((1, 14)))))
    assert raw.error()[0] == ErrorCode.MALFORMED  # count says 2, body holds 1
    big = wire.frame(MessageType.OPEN, 11, 2000, wire.ids_body(np.zeros(2000)))  # 8 012 bytes
    raw.send(big[:3000])
    raw.send(big[3000:])  # the oversized frame arrives in pieces and is skipped whole
    msg = raw.recv()
    assert msg.type == MessageType.ERROR and msg.request_id == 11
    assert wire.read_error(msg)[0] == ErrorCode.TOO_LARGE
    raw.send(wire.frame(0x42, 12, 0))
    assert raw.error()[0] == ErrorCode.UNKNOWN_TYPE
    opened = raw.request(MessageType.OPEN, 1, wire.ids_body([0]), rid=13)
    assert opened.type == MessageType.OPEN | wire.REPLY_BIT and opened.request_id == 13
    (sid,) = wire.read_ids(opened)
    reply = raw.request(MessageType.STEP, 1, wire.step_body([sid], np.zeros((1, 14))))
    assert wire.read_commands(reply).shape == (1, 2)
    commands += [step(t) for t in range(4, 8)]
    assert np.array_equal(np.array(commands), reference_commands(controllers[0], u))
    assert served.server.stats.errors["malformed"] == 3
    assert served.server.stats.errors["too_large"] == 1


def test_pipelined_requests_are_answered_in_order(serve) -> None:
    served = serve()
    raw = Raw(served.endpoint)
    (sid,) = wire.read_ids(raw.request(MessageType.OPEN, 1, wire.ids_body([1])))
    step = wire.step_body([sid], np.full((1, 14), 0.5))
    raw.send(
        wire.frame(MessageType.STEP, 100, 1, step)
        + wire.frame(MessageType.RESET, 101, 1, wire.ids_body([sid]))
        + wire.frame(MessageType.STEP, 102, 1, step)
        + wire.frame(MessageType.STEP, 103, 1, wire.step_body([sid], np.full((1, 14), np.nan)))
        + wire.frame(MessageType.CLOSE, 104, 1, wire.ids_body([sid]))
    )
    replies = [raw.recv() for _ in range(5)]
    assert [r.request_id for r in replies] == [100, 101, 102, 103, 104]
    assert [r.type for r in replies] == [0x84, 0x83, 0x84, 0xFF, 0x85]
    assert np.array_equal(wire.read_commands(replies[0]), wire.read_commands(replies[2]))


def test_requests_before_hello_are_refused(serve) -> None:
    served = serve()
    raw = Raw(served.endpoint, hello=False)
    raw.send(wire.frame(MessageType.OPEN, 1, 1, wire.ids_body([0])))
    assert raw.error()[0] == ErrorCode.UNAUTHORIZED
    assert raw.request(MessageType.HELLO, 0).type == MessageType.HELLO | wire.REPLY_BIT


# --- limits, token, disconnects ---------------------------------------------------------


def other_address() -> str | None:
    """An IPv4 address of this machine that is not loopback (None if it has none)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect(("10.255.255.255", 9))  # no packet is sent: this only picks a route
        address = probe.getsockname()[0]
    except OSError:
        return None
    finally:
        probe.close()
    return None if address.startswith("127.") else address


def test_the_server_listens_on_localhost_unless_told_otherwise(serve) -> None:
    served = serve()
    port = wire.parse_endpoint(served.endpoint)[1]
    assert served.server._listener.getsockname()[0] == "127.0.0.1"
    address = other_address()
    if address is not None:  # this machine's other interface does not reach it
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((address, port), timeout=2).close()
    everywhere = serve("serve.host=0.0.0.0")
    assert everywhere.server._listener.getsockname()[0] == "0.0.0.0"
    if address is not None:
        port = wire.parse_endpoint(everywhere.endpoint)[1]
        with connect(f"tcp://{address}:{port}") as server:
            assert server.n_controllers == 2


def test_a_disconnecting_client_frees_its_sessions(serve) -> None:
    served = serve()
    server = connect(served.endpoint)
    server.open_sessions([0, 1, 0, 1, 0])
    keeper = connect(served.endpoint)
    keeper.open_sessions([1])
    assert served.server.n_sessions == 6
    server.close()
    assert wait_for(lambda: served.server.n_sessions == 1)
    assert served.server.stats.sessions_dropped == 5
    keeper.close()


def test_the_session_limit_refuses_opens_beyond_it(serve) -> None:
    served = serve("serve.max_sessions=3")
    with connect(served.endpoint) as server:
        first = server.open_sessions([0, 1])
        with pytest.raises(RemoteError) as err:
            server.open_sessions([0, 0])
        assert err.value.code == ErrorCode.SESSION_LIMIT
        server.open_sessions([1])  # the third still fits
        server.close_sessions(first)
        server.open_sessions([0, 0])  # closing made room
    assert served.server.stats.sessions_peak == 3


def test_idle_sessions_expire(serve, sensors) -> None:
    served = serve("serve.idle_timeout_s=0.4")
    with connect(served.endpoint) as server:
        busy, idle = server.open(0), server.open(1)
        end = time.monotonic() + 1.2
        while time.monotonic() < end:  # one robot keeps driving, the other stops
            busy.step(sensors[0, 0])
            time.sleep(0.05)
        with pytest.raises(RemoteError) as err:
            idle.step(sensors[0, 0])
        assert err.value.code == ErrorCode.UNKNOWN_SESSION
        busy.step(sensors[0, 0])
    assert served.server.stats.sessions_expired == 1


def test_a_client_that_spoke_while_the_server_was_held_up_is_not_idle(serve, sensors) -> None:
    """In CI a fuzz case's flood kept the server from reading for longer than the idle
    timeout, and it expired the sessions of a client whose STEP was waiting unread."""
    served = serve("serve.idle_timeout_s=0.4")
    server = served.server
    held_up = threading.Event()
    process = server._process

    def slow_round() -> None:  # one round that takes twice the idle timeout, once
        if held_up.is_set():
            held_up.clear()
            time.sleep(0.8)
        process()

    server._process = slow_round
    with connect(served.endpoint) as client:
        session = client.open(0)
        session.step(sensors[0, 0])
        held_up.set()
        time.sleep(0.2)  # the server is inside the long round when the STEP arrives
        session.step(sensors[0, 0])  # UNKNOWN_SESSION if its sessions were expired
        session.step(sensors[0, 0])
    assert server.stats.sessions_expired == 0
    # a client that really goes quiet still expires
    with connect(served.endpoint) as client:
        client.open(1)
        assert wait_for(lambda: server.stats.sessions_expired == 1, timeout=3)


def test_a_silent_connection_without_sessions_is_closed(serve) -> None:
    served = serve("serve.idle_timeout_s=0.3")
    raw = Raw(served.endpoint, hello=False)
    assert wait_for(lambda: served.server.n_connections == 0, timeout=3)
    assert raw.sock.recv(1) == b""  # the server closed it


def test_the_connection_limit_refuses_one_more(serve) -> None:
    served = serve("serve.max_connections=1")
    with connect(served.endpoint):
        with pytest.raises(RemoteError) as err:
            connect(served.endpoint)
        assert err.value.code == ErrorCode.CONNECTION_LIMIT


def test_a_token_is_required_when_set(serve, monkeypatch) -> None:
    served = serve(token="s3cret")
    monkeypatch.delenv("TMAZE_SERVE_TOKEN", raising=False)
    for token in (None, "wrong"):
        with pytest.raises(RemoteError) as err:
            connect(served.endpoint, token=token)
        assert err.value.code == ErrorCode.UNAUTHORIZED
    with connect(served.endpoint, token="s3cret") as server:
        server.open(0)
    monkeypatch.setenv("TMAZE_SERVE_TOKEN", "s3cret")
    with connect(served.endpoint) as server:  # taken from the environment
        server.open(0)
    assert wait_for(lambda: served.server.n_connections == 0)


# --- what a client may hold: HELLO deadline, slots, session quota (issue 19) ------------


def test_connections_without_hello_are_closed_at_the_hello_deadline(serve, sensors) -> None:
    """Silent connections (and one that talks but never says a good HELLO) are closed
    ``serve.hello_timeout_s`` after they connected, with one error line, although
    ``serve.idle_timeout_s`` (600 s) is far away; clients that said HELLO stay."""
    served = serve("serve.hello_timeout_s=1", token="s3cret")
    silent = [Raw(served.endpoint, hello=False) for _ in range(5)]
    chatty = Raw(served.endpoint, hello=False)
    assert chatty.request(MessageType.OPEN, 1, wire.ids_body([0])).type == MessageType.ERROR
    quiet = Raw(served.endpoint, hello=False)  # says HELLO, then nothing (no sessions)
    assert quiet.request(MessageType.HELLO, 0, b"s3cret").type == MessageType.HELLO | wire.REPLY_BIT
    with connect(served.endpoint, token="s3cret") as client:
        robot = client.open(0)
        assert served.server.n_connections == 8
        assert wait_for(lambda: served.server.n_connections == 2, timeout=10)
        assert served.server.n_pending == 0
        for raw in [*silent, chatty]:
            code, index, text = raw.error()
            assert (code, index) == (ErrorCode.UNAUTHORIZED, wire.NO_INDEX)
            assert text == "no HELLO within 1 s of connecting"
            assert raw.sock.recv(1) == b""  # closed
        robot.step(sensors[0, 0])
        opened = quiet.request(MessageType.OPEN, 1, wire.ids_body([1]))
        assert opened.type == MessageType.OPEN | wire.REPLY_BIT
    assert served.server.stats.hello_timeouts == 6
    for raw in [*silent, chatty, quiet]:
        raw.sock.close()


def test_connections_without_hello_cannot_lock_out_a_token_holder(serve, sensors, caplog) -> None:
    """Issue 19: silent connections held every slot for idle_timeout_s, a token holder
    included. Now they take at most serve.max_pending_connections slots and a newcomer
    evicts the oldest of them; a client that said HELLO is never evicted, and only clients
    that said HELLO can fill the server. The evictions are summed up in the log, not one
    line each."""
    caplog.set_level(logging.DEBUG, logger="tmaze.serve.server")
    served = serve(
        "serve.max_connections=8",
        "serve.max_pending_connections=4",
        "serve.hello_timeout_s=60",  # the deadline is not what lets the token holder in
        token="s3cret",
    )
    silent = [Raw(served.endpoint, hello=False) for _ in range(20)]
    # the kernel queues connections in order: the server takes all 20 before this one
    first = connect(served.endpoint, token="s3cret", timeout=5)
    robot = first.open(0)
    robot.step(sensors[0, 0])
    assert (served.server.n_connections, served.server.n_pending) == (4, 3)
    silent += [Raw(served.endpoint, hello=False) for _ in range(20)]
    assert wait_for(lambda: served.server.stats.connections == 41)
    assert (served.server.n_connections, served.server.n_pending) == (5, 4)
    robot.step(sensors[0, 1])  # still served
    others = [connect(served.endpoint, token="s3cret", timeout=5) for _ in range(7)]
    for client in others:
        client.open(1).step(sensors[1, 0])
    assert (served.server.n_connections, served.server.n_pending) == (8, 0)
    with pytest.raises(RemoteError) as err:  # every slot is a token holder's: full
        connect(served.endpoint, token="s3cret", timeout=5)
    assert err.value.code == ErrorCode.CONNECTION_LIMIT
    for raw in silent:
        code, _, text = raw.error()
        assert code == ErrorCode.CONNECTION_LIMIT and text.startswith("evicted before HELLO")
        assert raw.sock.recv(1) == b""
    assert served.server.stats.connections_evicted == 40
    for client in [first, *others]:
        client.close()
    served.stop()
    records = [r for r in caplog.records if r.name == "tmaze.serve.server"]
    info = [r.getMessage() for r in records if r.levelno >= logging.INFO]
    assert sum("connected" in m for m in info) == 8  # the clients that said HELLO
    summaries = [m for m in info if "before HELLO since the last such line" in m]
    assert summaries == [  # the first at once, the rest at most every 10 s (here: at stop)
        "connections closed before HELLO since the last such line: 1 evicted for a newer "
        "connection",
        "connections closed before HELLO since the last such line: 39 evicted for a newer "
        "connection; 1 refused (every slot held by a client that said HELLO)",
    ]
    for raw in silent:
        raw.sock.close()


def test_a_connection_past_its_session_quota_is_refused_and_others_go_on(
    serve, controllers, sensors
) -> None:
    served = serve("serve.max_sessions_per_connection=3")
    with connect(served.endpoint) as greedy, connect(served.endpoint) as other:
        mine = list(greedy.open_sessions([0, 1]))
        with pytest.raises(RemoteError) as err:
            greedy.open_sessions([0, 1])
        assert (err.value.code, err.value.index) == (ErrorCode.SESSION_LIMIT, 1)
        assert str(err.value) == (
            "SESSION_LIMIT: 2 more sessions would exceed this connection's quota of 3 "
            "(2 open on it)"
        )
        assert served.server.n_sessions == 2  # all or nothing
        mine += list(greedy.open_sessions([1]))  # the third fits
        with pytest.raises(RemoteError) as err:
            greedy.open(0)
        assert (err.value.code, err.value.index) == (ErrorCode.SESSION_LIMIT, 0)
        plan = [0, 1, 1]  # the controllers of ``mine``
        theirs = other.open_sessions(plan)  # another connection has a quota of its own
        u = sensors[:3, :4]
        got_mine = np.stack([greedy.step(mine, u[:, t]) for t in range(4)], axis=1)
        got_theirs = np.stack([other.step(theirs, u[:, t]) for t in range(4)], axis=1)
        for j, c in enumerate(plan):  # the refusals changed no session
            expected = reference_commands(controllers[c], u[j])
            assert np.array_equal(got_mine[j], expected)
            assert np.array_equal(got_theirs[j], expected)
        greedy.close_sessions(mine[:1])
        greedy.open(0)  # closing made room
        assert greedy.info.details["max_sessions_per_connection"] == 3  # said in HELLO
    assert served.server.stats.errors["session_limit"] == 2


# --- the server goes away: one clear error, not a hang ----------------------------------


def test_a_client_whose_server_stopped_gets_server_gone(serve, sensors) -> None:
    served = serve()
    server = connect(served.endpoint)
    robot = server.open(0)
    robot.step(sensors[0, 0])
    served.stop()
    start = time.monotonic()
    with pytest.raises(ServerGone, match=r"closed the connection|dropped"):
        robot.step(sensors[0, 1])
    assert time.monotonic() - start < 2
    with pytest.raises(ServerGone, match="is closed"):
        robot.step(sensors[0, 1])


def test_a_silent_server_times_out_and_a_missing_one_is_refused() -> None:
    listener = socket.create_server(("127.0.0.1", 0))  # accepts, never answers
    endpoint = wire.format_endpoint("127.0.0.1", listener.getsockname()[1])
    start = time.monotonic()
    with pytest.raises(ServerGone, match=r"no reply within 0.3 s"):
        connect(endpoint, timeout=0.3)
    assert time.monotonic() - start < 2
    listener.close()
    with pytest.raises(ServerGone, match="cannot connect"):
        connect(endpoint, timeout=0.3)


# --- configuration ----------------------------------------------------------------------


def test_serve_config_composes_and_its_bad_values_name_the_key(monkeypatch) -> None:
    with pytest.raises(ConfigError, match=r"^inputs\.controllers: "):  # what to serve: required
        validate(compose_config("serve"))
    run_id = "inputs.controllers=" + "0" * 32
    cfg = compose_config("serve", [run_id])
    validate(cfg)
    assert cfg.serve.host == "127.0.0.1" and cfg.force is True
    assert compose_config("evaluate").serve is None
    monkeypatch.delenv("TMAZE_SERVE_TOKEN", raising=False)
    for override, key in [
        ("serve.port=70000", "serve.port"),
        ("serve.max_sessions=0", "serve.max_sessions"),
        ("serve.max_sessions_per_connection=0", "serve.max_sessions_per_connection"),
        ("serve.max_pending_connections=0", "serve.max_pending_connections"),
        ("serve.hello_timeout_s=0", "serve.hello_timeout_s"),
        ("serve.hello_timeout_s=-1", "serve.hello_timeout_s"),
        ("serve.engine=gpu", "serve.engine"),
        ("serve.reservoir=-1", "serve.reservoir"),
        ("serve.reservoir=first", "serve.reservoir"),
        ("serve.realtime_priority=100", "serve.realtime_priority"),
        ("serve.require_token=true", "serve.require_token"),
        ("evaluator.engine=remote", "evaluator.endpoint"),
        ("evaluator.engine=remote evaluator.endpoint=nohost", "evaluator.endpoint"),
    ]:
        with pytest.raises(ConfigError) as err:
            validate(compose_config("serve", [run_id, *override.split()]))
        assert str(err.value).startswith(f"{key}: got ") and "allowed" in str(err.value)
    monkeypatch.setenv("TMAZE_SERVE_TOKEN", "x")
    validate(compose_config("serve", [run_id, "serve.require_token=true"]))
    remote = ["evaluator.engine=remote", "evaluator.endpoint=tcp://127.0.0.1:5757"]
    validate(compose_config("evaluate", remote))
    with pytest.raises(ConfigError, match="paper stage"):  # it trains its own controllers
        validate(compose_config("paper", remote))


def test_a_realtime_server_runs_its_event_loop_sched_fifo(controllers, tmp_path) -> None:
    """``serve.realtime_priority`` puts the serving thread under SCHED_FIFO (where this
    process may; elsewhere the config is refused before anything starts)."""
    from tmaze.serve.priority import realtime_permitted
    from tmaze.serve.stage import serve_until_signal

    overrides = ["inputs.controllers=" + "0" * 32, "serve.realtime_priority=5"]
    if not realtime_permitted(5):
        with pytest.raises(ConfigError, match=r"^serve\.realtime_priority: got 5"):
            validate(compose_config("serve", overrides))
        return
    validate(compose_config("serve", overrides))
    config = settings("serve.realtime_priority=5")
    server = ControllerServer(make_engine(controllers, config.engine), config)
    server.bind()
    result: list = []
    thread = threading.Thread(target=lambda: result.append(serve_until_signal(server, tmp_path)))
    thread.start()
    try:
        assert wait_for(lambda: (tmp_path / "endpoint").exists())
        assert os.sched_getscheduler(thread.native_id) == os.SCHED_FIFO
        assert os.sched_getparam(thread.native_id).sched_priority == 5
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only the serving thread
        with connect(server.endpoint) as client:
            client.open(0).step(np.zeros(client.n_inputs))
    finally:
        server.stop()
        thread.join(10)
    assert result and result[0][0].robot_steps == 1


# --- MLflow model URIs ------------------------------------------------------------------


def test_model_and_run_uris_resolve_to_verified_controllers(tmp_path, monkeypatch, sensors):
    """``inputs.controllers`` of the serve stage as ``models:/`` (a logged controller set:
    arrays + YAML, no code run) and ``runs:/<id>/controllers``: downloaded, verified
    against the recorded digest, stepping exactly like the controllers that were logged;
    ``serve.reservoir`` serves all of them, the best or one by index."""
    import mlflow

    from tmaze import tracking
    from tmaze.models.store import save_controllers
    from tmaze.protocol import train_controllers
    from tmaze.serve.stage import load_served_controllers
    from tmaze.tracking.models import log_controllers
    from tmaze.tracking.provenance import fetch

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(tracking.PARENT_RUN_ENV, raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    train_cfg = compose_config(
        "train", [*SMALL, "tracking=sqlite", "protocol.reservoirs=3", "tracking.register=true"]
    )
    store = tracking.configure(train_cfg.tracking)
    trained = train_controllers(train_cfg, progress=False)
    sha = save_controllers([t.controller for t in trained], train_cfg.model, tmp_path / "c")
    with mlflow.start_run(experiment_id=store.experiment_id) as run:
        mlflow.log_artifacts(str(tmp_path / "c"), "controllers")
        mlflow.set_tags({"tmaze.sha256.controllers": sha, "tmaze.kind": "stage"})
        mlflow.set_tag("tmaze.stage", "train")
        logged = log_controllers(
            run.info.run_id, store.experiment_id, train_cfg, trained, register=True
        )

    def served(spec: str, *overrides: str):
        cfg = compose_config("serve", ["tracking=sqlite", f"inputs.controllers={spec}", *overrides])
        validate(cfg)
        (found,) = tracking.resolve_inputs(cfg, ["controllers"], store.experiment_id).values()
        found = fetch(found, tmp_path / "fetched")
        return load_served_controllers(found.path, found.expected_sha256, cfg, found.source)

    u = sensors[0, :15]
    expected = [reference_commands(t.controller, u) for t in trained]
    best = int(np.argmin([t.metrics["nrmse_turn"] for t in trained]))
    assert logged.best == best
    whole = served(logged.uri)  # serve.reservoir=all: the set, as from its train run
    assert whole.source == logged.uri and whole.reservoirs == [0, 1, 2]
    from_run = served(f"runs:/{run.info.run_id}/controllers")
    assert from_run.sha256 == sha and from_run.reservoirs == [0, 1, 2]
    for r in range(3):
        assert np.array_equal(reference_commands(whole.controllers[r], u), expected[r])
        assert np.array_equal(reference_commands(from_run.controllers[r], u), expected[r])
        one = served(logged.uri, f"serve.reservoir={r}")
        assert len(one.controllers) == 1 and one.reservoirs == [r]
        assert one.source == f"{logged.uri} (reservoir {r})"
        assert np.array_equal(reference_commands(one.controllers[0], u), expected[r])
    for spec in (logged.uri, "models:/tmaze-A-s7-esn@best", "models:/tmaze-A-s7-esn/1"):
        chosen = served(spec, "serve.reservoir=best")
        assert chosen.reservoirs == [best]
        assert np.array_equal(reference_commands(chosen.controllers[0], u), expected[best])

    def over_tcp(spec: str, *overrides: str) -> tuple[list[np.ndarray], dict]:
        # the server pipelines.serve runs, over a real socket: each controller's commands
        loaded = served(spec, *overrides)
        cfg = compose_config("serve", [f"inputs.controllers={spec}", "serve.port=0", *overrides])
        server = open_server(cfg, loaded)
        thread = threading.Thread(target=server.serve, daemon=True)
        thread.start()
        try:
            with connect(server.endpoint) as client:
                sessions = [client.open(controller=i) for i in range(len(loaded.controllers))]
                out = [np.array([s.step(x) for x in u]) for s in sessions]
                return out, client.info.details["controllers"]
        finally:
            server.stop()
            thread.join(30)

    commands, details = over_tcp(logged.uri)  # every reservoir of the one model
    assert details["reservoirs"] == [0, 1, 2] and details["source"] == logged.uri
    for r in range(3):
        assert np.array_equal(commands[r], expected[r])
        (alone,), details = over_tcp(logged.uri, f"serve.reservoir={r}")
        assert details["reservoirs"] == [r] and np.array_equal(alone, expected[r])
    # a train run's product names no best without its training record: an index does
    with pytest.raises(ConfigError, match=r"^serve\.reservoir: got 'best', but these 3"):
        served(f"runs:/{run.info.run_id}/controllers", "serve.reservoir=best")
    with pytest.raises(ConfigError, match=r"^serve\.reservoir: got 3; allowed: best or .*0\.\.2"):
        served(logged.uri, "serve.reservoir=3")
    with pytest.raises(ConfigError, match=r"inputs\.controllers"):  # only serve takes models:/
        validate(
            compose_config("evaluate", ["tracking=sqlite", f"inputs.controllers={logged.uri}"])
        )


# --- the stages, as a user runs them ----------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
STAGE_QUICK = [
    "protocol.reservoirs=2",
    "protocol.runs_per_reservoir=4",
    "demonstrator.n_demos=6",
    "model.nodes.reservoir.units=60",
]


TOKEN = "tok-7f3a9c"
STAGE_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "TMAZE_SERVE_TOKEN": TOKEN}


def stage_process(tmp_path: Path, stage: str, *overrides: str, out: Path):
    """``python -m pipelines.<stage>`` run to its end in ``tmp_path``, output in ``out``."""
    return subprocess.run(
        [sys.executable, "-m", f"pipelines.{stage}", *overrides, f"hydra.run.dir={out}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=STAGE_ENV,
        timeout=600,
    )


def run_stage(tmp_path: Path, stage: str, *overrides: str, name: str) -> Path:
    out = tmp_path / name
    proc = stage_process(tmp_path, stage, *overrides, out=out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.slow
def test_serve_and_remote_evaluate_stages_equal_in_process_and_stop_on_sigterm(tmp_path):
    """train → serve (by train run id, token required) → evaluate engine=remote gives the
    in-process evaluate's table; SIGTERM ends the serve run FINISHED with its counters, and
    the token is recorded nowhere."""
    import mlflow

    run_stage(tmp_path, "train", *STAGE_QUICK, name="train")
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    train_run = mlflow.search_runs(search_all_experiments=True).iloc[0]["run_id"]
    serve_out = tmp_path / "serve"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipelines.serve",
            f"inputs.controllers={train_run}",
            "serve.port=0",
            "serve.require_token=true",
            f"hydra.run.dir={serve_out}",
        ],
        cwd=tmp_path,
        env=STAGE_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_for(lambda: (serve_out / "endpoint").exists(), timeout=120), "no endpoint"
        endpoint = (serve_out / "endpoint").read_text().strip()
        remote = run_stage(
            tmp_path,
            "evaluate",
            *STAGE_QUICK,
            "evaluator.engine=remote",
            f"evaluator.endpoint={endpoint}",
            name="remote",
        )
        local = run_stage(tmp_path, "evaluate", *STAGE_QUICK, "force=true", name="local")
        client = connect(endpoint, token=TOKEN)
        client.open(0)
        server.send_signal(signal.SIGTERM)
        _, stderr = server.communicate(timeout=60)
    finally:
        if server.poll() is None:
            server.kill()
    assert server.returncode == 0, stderr[-3000:]
    with pytest.raises(ServerGone):
        client.open(0)
    mine = json.loads((remote / "tables.json").read_text())
    theirs = json.loads((local / "tables.json").read_text())
    assert mine == theirs
    with np.load(remote / "episodes.npz") as a, np.load(local / "episodes.npz") as b:
        for key in a.files:
            equal_nan = a[key].dtype.kind == "f"  # cue_lost / turn_start hold NaN
            assert np.array_equal(a[key], b[key], equal_nan=equal_nan), key

    runs = mlflow.search_runs(search_all_experiments=True)
    serve_run = runs[runs["tags.tmaze.stage"] == "serve"].iloc[0]
    assert serve_run["status"] == "FINISHED"
    assert serve_run["tags.tmaze.controllers"] == train_run
    assert serve_run["tags.tmaze.serve.stopped_by"] == "SIGTERM"
    assert serve_run["metrics.sessions_opened"] == 2 * 4 + 1
    steps = 2 * 4 * (20 + 38)
    assert serve_run["metrics.robot_steps"] == steps
    assert serve_run["metrics.latency_p99_ms"] > 0
    remote_run = runs[
        runs["tags.tmaze.serve.endpoint"].eq(endpoint) & runs["tags.tmaze.stage"].eq("evaluate")
    ]
    assert remote_run.iloc[0]["tags.tmaze.controllers"] == train_run
    assert not (serve_out / "endpoint").exists()
    recorded = json.dumps(serve_run.dropna().to_dict(), default=str)
    config = mlflow.artifacts.load_text(f"runs:/{serve_run['run_id']}/config.yaml")
    assert TOKEN not in recorded and TOKEN not in config and "token_env" in config


@pytest.mark.slow
def test_the_realtime_benchmark_runs_and_writes_its_figures(tmp_path):
    """No timing assertions (they depend on the machine): the run completes, the remote
    closed loop equals the in-process one, and every figure the README quotes is there."""
    out = tmp_path / "realtime.json"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.realtime", "--quick", "--output", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=STAGE_ENV,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(out.read_text())
    sections = {"one_robot", "one_robot_sleeping", "one_robot_realtime", "many_robots"}
    assert {"command", "machine", "config", "targets", *sections} <= set(results)
    assert results["one_robot_sleeping"]["round_trip"]["p50_ms"] > 0
    fifo = results["one_robot_realtime"]
    assert not fifo["permitted"] or fifo["round_trip"]["p50_ms"] > 0
    assert results["many_robots"]["closed_loop"]["identical_arrays"] is True
    assert results["one_robot"]["round_trip"]["p50_ms"] > 0
    assert results["many_robots"]["server"]["robot_steps"] > 0
    assert results["many_robots"]["server_cost_per_step"]["server_engine_mean_ms"] > 0
