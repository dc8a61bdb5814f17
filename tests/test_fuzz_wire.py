"""The wire fuzz (``benchmarks/fuzz_wire.py``, issue 19): every attack family against a
real server over TCP — refused with a documented error (or closed where the docs say so) or
answered right; never a traceback, a crash, a hang or nonsense; a control client is served
after every family and a victim connection's sessions step on untouched.

The fast tests run a few cases of each family against :class:`ControllerServer` serving in
a thread of this process (the code ``pipelines.serve`` runs), with short deadlines so the
silence and slowloris cases take well under a second; the fuzzer's oracle is checked on
servers with planted faults. The slow test runs the whole fuzz against the real stage.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from benchmarks import fuzz_wire as fw
from tests.conftest import compose_config
from tests.test_serve import SMALL, Served, wait_for
from tmaze.serve.wire import ErrorCode, MessageType

REPO = Path(__file__).resolve().parents[1]
#: Like the CLI's server, with deadlines short enough for fast tests.
OVERRIDES = {
    "hello_timeout_s": 0.4,
    "idle_timeout_s": 0.8,
    "max_sessions_per_connection": 4,
    "max_message_bytes": 65536,
}
CASES = 3  # per family
SLOWLORIS_MAX_PACE_S = 0.05  # the fast tests' slowloris cases send a byte at most this often


@pytest.fixture(scope="module")
def controllers() -> list:
    from tmaze.protocol import train_one

    cfg = compose_config("train", SMALL)
    return [train_one(cfg, 0).controller, train_one(cfg, 1).controller]


def start(controllers, **settings: float) -> tuple[Served, fw.Context]:
    overrides = [f"serve.{k}={v}" for k, v in (OVERRIDES | settings).items()]
    served = Served(controllers, *overrides, token=fw.TOKEN)
    target = fw.ThreadTarget(served.server, served.thread)
    limits = fw.limits_of(served.endpoint, fw.TOKEN)
    return served, fw.Context(target, fw.TOKEN.encode(), limits, fw.Reference(controllers, 0))


def stop(served: Served, ctx: fw.Context) -> None:
    ctx.target.detach()  # type: ignore[attr-defined]
    if served.thread.is_alive():
        served.stop()


@pytest.fixture(scope="module")
def fuzzing(controllers) -> Iterator[tuple[Served, fw.Context, fw.Victim]]:
    served, ctx = start(controllers)
    victim = fw.Victim(ctx)
    yield served, ctx, victim
    victim.stop()
    stop(served, ctx)


def cases_of(family: str, n: int = CASES) -> list[fw.Case]:
    if family == "half_close":  # the slow reader has a test of its own (below)
        return [c for c in fw.make_cases(family, n + 1) if not c.recv_pause][:n]
    if family != "slowloris":
        return fw.make_cases(family, n)
    fast = [c for c in fw.make_cases(family, 24) if c.pace <= SLOWLORIS_MAX_PACE_S]
    before = [c for c in fast if not c.hello][:1]
    return before + [c for c in fast if c.hello][: n - 1]


def not_clean(outcomes) -> list:
    return [(o.index, o.variant, o.kind, o.detail) for o in outcomes if o.kind not in fw.CLEAN]


@pytest.mark.parametrize("family", fw.FAMILY_NAMES)
def test_an_attack_family_is_refused_or_answered_and_the_server_goes_on(fuzzing, family):
    served, ctx, victim = fuzzing
    cases = cases_of(family)
    outcomes = fw.run_cases(cases, ctx, victim)
    assert len(outcomes) == len(cases) >= 2
    assert not not_clean(outcomes)
    assert fw.control_check(ctx) is None
    assert not victim.take_problems()
    # nothing leaks: the victim's connection and its two sessions are all the server holds
    assert wait_for(lambda: (served.server.n_connections, served.server.n_sessions) == (1, 2))


def test_cases_are_the_same_for_a_seed_and_cover_every_family() -> None:
    a = [(c.family, c.variant) for f in fw.FAMILY_NAMES for c in fw.make_cases(f, 5, seed=3)]
    b = [(c.family, c.variant) for f in fw.FAMILY_NAMES for c in fw.make_cases(f, 5, seed=3)]
    assert a == b and len(a) == 5 * len(fw.FAMILY_NAMES) == 70
    assert a != [(c.family, c.variant) for f in fw.FAMILY_NAMES for c in fw.make_cases(f, 5, 4)]


def test_the_model_predicts_the_documented_refusals(fuzzing) -> None:
    """The oracle itself on the docs' rules: codes and item indices."""
    _, ctx, _ = fuzzing
    model = fw.Model(ctx)
    (e,) = model.feed(fw.ids_frame(MessageType.OPEN, 5, [0]))
    assert e.codes == {ErrorCode.UNAUTHORIZED: None} and not e.closes
    (e,) = model.feed(fw.fr(MessageType.HELLO, 6, 0, b"nope"))
    assert e.codes == {ErrorCode.UNAUTHORIZED: None} and e.closes and model.closed
    model = fw.Model(ctx)
    model.feed(fw.fr(MessageType.HELLO, 1, 0, ctx.token))
    (e,) = model.feed(fw.ids_frame(MessageType.OPEN, 2, [0, 1, 0, 1, 0]))
    assert e.codes == {ErrorCode.SESSION_LIMIT: 4}
    (e,) = model.feed(fw.ids_frame(MessageType.OPEN, 2, [0, 9]))
    assert e.codes == {ErrorCode.BAD_CONTROLLER: 1}
    big = fw.wire.LENGTH.pack(ctx.limits.max_message_bytes + 1) + bytes(20)
    (e,) = model.feed(big)
    assert e.codes == {ErrorCode.TOO_LARGE: None} and model.skip and not model.in_sync()


def test_a_half_closed_client_gets_every_reply_before_the_close(controllers) -> None:
    """The bug the fuzz found: a client that pipelines its requests, shuts its side
    (``shutdown(SHUT_WR)``) and then reads lost its last replies — the server closed the
    connection on EOF with replies still queued (more than the kernel's buffers hold), the
    last one cut mid-frame."""
    served, ctx = start(controllers, idle_timeout_s=60)  # it sends nothing while it reads
    try:
        w = fw.Wire(ctx)
        n = 30000  # 0.9 MB of HELLOs, ~9 MB of replies: more than the kernel's buffers
        w.send(b"".join(fw.fr(MessageType.HELLO, k, 0, ctx.token) for k in range(n)))
        w.sock.shutdown(fw.socket.SHUT_WR)
        w.recv_pause = 0.01  # then a slow reader: 64 KiB per 10 ms
        while w.eof is None:
            w._drain(1.0)
        assert [m.request_id for m in w.replies] == list(range(n)) and not w.inbuf
        assert wait_for(lambda: served.server.n_connections == 0)
    finally:
        stop(served, ctx)


# --- the oracle catches planted faults --------------------------------------------------


def test_a_server_that_steps_wrong_is_nonsense(controllers) -> None:
    served, ctx = start(controllers)
    engine = served.server.engine
    step = engine.step
    engine.step = lambda handles, u: np.nextafter(step(handles, u), np.inf)  # 1 ulp off
    try:
        outcomes = fw.run_cases(fw.make_cases("step_floats", 8), ctx)
    finally:
        stop(served, ctx)
    assert {o.kind for o in outcomes if "subnormal" in o.variant} == {"nonsense"}
    assert "controller's own" in next(o.detail for o in outcomes if o.kind == "nonsense")


def test_a_server_that_fails_on_a_request_is_a_traceback(controllers) -> None:
    served, ctx = start(controllers)
    engine = served.server.engine
    step = engine.step

    def fragile(handles, u):
        if (np.abs(u) > 1e300).any():
            raise FloatingPointError("overflow")
        return step(handles, u)

    engine.step = fragile
    try:
        outcomes = fw.run_cases([fw.make_cases("step_floats", 10)[9]], ctx)  # "huge"
    finally:
        stop(served, ctx)
    assert [o.kind for o in outcomes] == ["traceback"]
    assert "INTERNAL" in outcomes[0].detail


def test_a_server_that_takes_any_token_is_nonsense(controllers) -> None:
    served, ctx = start(controllers)
    served.server._token = None  # the auth check planted out
    try:
        outcomes = fw.run_cases(fw.make_cases("hello", 1), ctx)  # a wrong token
    finally:
        stop(served, ctx)
    assert [o.kind for o in outcomes] == ["nonsense"]
    assert "answered" in outcomes[0].detail


def test_a_server_that_never_closes_a_silent_client_is_a_hang(controllers, monkeypatch):
    monkeypatch.setattr(fw, "DEADLINE_MARGIN_S", 0.5)
    served, ctx = start(controllers, idle_timeout_s=600)  # the idle deadline is far
    served.server._expire_hello = lambda now, hello: None  # the HELLO deadline planted out
    before = [c for c in fw.make_cases("truncated_silence", 8) if not c.hello][:1]
    try:
        outcomes = fw.run_cases(before, ctx)
    finally:
        stop(served, ctx)
    assert [o.kind for o in outcomes] == ["hang"]


def test_a_dead_server_is_a_crash(controllers) -> None:
    served, ctx = start(controllers)
    served.stop()
    try:
        outcomes = fw.run_cases(fw.make_cases("flood", 2), ctx)
    finally:
        stop(served, ctx)
    assert outcomes[0].kind == "crash"


# --- the whole fuzz, against the real stage ---------------------------------------------


@pytest.mark.slow
def test_the_wire_fuzz_against_pipelines_serve_is_clean(tmp_path) -> None:
    out = tmp_path / "fuzz_wire.json"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.fuzz_wire", "--output", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(out.read_text())
    assert results["cases"] >= 400 and results["not_clean"] == [], results["not_clean"][:5]
    assert set(results["per_family"]) == set(fw.FAMILY_NAMES)
    assert all(sum(c.values()) > 0 for c in results["per_family"].values())
    assert results["server_exit"] == "SIGTERM, exit 0"
