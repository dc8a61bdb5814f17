"""Idle and hostile clients against the controller server (issue 19).

    python -m benchmarks.idle_clients            # ~1-2 minutes on 2 cores
    python -m benchmarks.idle_clients --quick    # smoke run (100 idle connections)

Issue 19 found that 64 connections that never send HELLO held every connection slot for
``serve.idle_timeout_s`` (600 s), locking out every client, a token holder included. This
script starts the real stage ``python -m pipelines.serve`` (a separate process, localhost,
tracking off, a token required) on two trained controllers and, in this process:

1. **held, default limits**: opens ``--idle`` (1 000) TCP connections to it that never send a
   byte and holds them open; then an authenticated client connects, says HELLO, opens a
   session and steps it — ``--trials`` times, each on a new connection, timed from before
   ``connect`` to the STEP reply — and steps one session ``--steps`` times (round trip) with
   and without the idle connections. The server keeps ``serve.max_pending_connections`` (16)
   of them and evicts the oldest for each newcomer.
2. **held by the server**: the same with ``serve.max_connections=1100``,
   ``serve.max_pending_connections=1000`` and ``serve.hello_timeout_s=60``, so the server
   really holds all 1 000 idle sockets while the client is served.
3. **HELLO deadline**: 1 000 idle connections held with ``serve.hello_timeout_s=2`` (and the
   limits of 2): how long until the server has closed every one.
4. **churn**: another process opens idle connections as fast as it can (holding the latest
   200, closing older ones) while the authenticated client connects and steps ``--trials``
   times: what share of first attempts succeeds, and how long they take.
5. **quota**: one connection opens sessions 100 at a time until refused
   (``serve.max_sessions_per_connection``, default 1 000).

Results are printed and written as JSON (``--output``). Loopback only; every socket this
script opens is closed before it ends; the server is stopped with SIGTERM after each section
(its final counters are part of the results).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported anywhere, and for the server process

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import select  # noqa: E402
import socket  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.closed_loop import machine_info  # noqa: E402
from benchmarks.realtime import percentiles, served  # noqa: E402

TOKEN = "idle-clients-benchmark"
CELL = ["env=A", "robot=sensors7", "tracking=off", "protocol.reservoirs=2"]
QUICK_CELL = [*CELL, "demonstrator.n_demos=8", "model.nodes.reservoir.units=100"]
TARGET_S = 1.0  # [s] issue 19: connect, open a session and step within this
CHURN_HOLD = 200  # the churn attacker keeps its latest this many connections open
CHURN_MAX_S = 30.0  # [s] the churn attacker stops by itself after this, whatever happens


def raise_fd_limit(needed: int) -> dict:
    """Raise this process's soft open-file limit to at least ``needed`` (up to the hard
    limit); the server process started afterwards inherits it. Returns the limits."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    ceiling = hard if hard != resource.RLIM_INFINITY else needed
    if soft != resource.RLIM_INFINITY and soft < needed:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(needed, ceiling), hard))
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        raise SystemExit(f"need {needed} open files; this process may have {soft} (ulimit -n)")
    return {"soft": soft, "hard": hard}


@contextlib.contextmanager
def idle_connections(endpoint: str, n: int) -> Iterator[list[socket.socket]]:
    """``n`` TCP connections to ``endpoint`` that never send anything; closed on exit."""
    from tmaze.serve import wire

    address = wire.parse_endpoint(endpoint)
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            sock = socket.create_connection(address, timeout=5)
            sock.setblocking(False)
            socks.append(sock)
        yield socks
    finally:
        for sock in socks:
            sock.close()


def still_open(socks: list[socket.socket]) -> int:
    """How many of ``socks`` the server has not closed (nothing to read on them)."""
    n = 0
    for sock in socks:
        readable, _, _ = select.select([sock], [], [], 0)
        n += not readable  # the server's error frame and EOF both make it readable
    return n


def authenticated_trial(endpoint: str, n_steps: int = 1) -> dict:
    """Connect with the token, open one session, step it ``n_steps`` times; the time [s]
    from before ``connect`` to the first STEP reply, or the error."""
    from tmaze.serve import RemoteError, ServerGone, connect

    start = time.perf_counter()
    try:
        with connect(endpoint, token=TOKEN, timeout=10) as client:
            robot = client.open(0)
            robot.step(np.zeros(client.n_inputs))
            elapsed = time.perf_counter() - start
            trips = []
            for _ in range(n_steps - 1):
                t0 = time.perf_counter()
                robot.step(np.zeros(client.n_inputs))
                trips.append(time.perf_counter() - t0)
    except (RemoteError, ServerGone) as err:
        return {"ok": False, "seconds": time.perf_counter() - start, "error": str(err)}
    return {"ok": True, "seconds": elapsed, "round_trips": trips}


def trials_summary(trials: list[dict]) -> dict:
    ok = [t["seconds"] for t in trials if t["ok"]]
    out = {
        "trials": len(trials),
        "succeeded": len(ok),
        "errors": sorted({t["error"] for t in trials if not t["ok"]}),
    }
    if ok:
        out |= {
            "connect_open_step_first_s": trials[0]["seconds"] if trials[0]["ok"] else None,
            "connect_open_step_median_s": float(np.median(ok)),
            "connect_open_step_max_s": float(max(ok)),
            "within_target": bool(len(ok) == len(trials) and max(ok) <= TARGET_S),
        }
    return out


def bench_held(endpoint: str, n_idle: int, trials: int, steps: int) -> dict:
    """A session's round trips without idle connections, then ``trials`` authenticated
    connect-open-step's and the same round trips with ``n_idle`` idle connections held."""
    before = authenticated_trial(endpoint, steps)
    t0 = time.perf_counter()
    with idle_connections(endpoint, n_idle) as socks:
        opened_s = time.perf_counter() - t0
        runs = [authenticated_trial(endpoint) for _ in range(trials)]
        during = authenticated_trial(endpoint, steps)
        held = still_open(socks)
    return {
        "idle_connections": n_idle,
        "idle_opened_in_s": opened_s,
        "idle_still_held_by_server": held,
        "authenticated": trials_summary(runs),
        "step_round_trip_without_idle": percentiles(before["round_trips"]),
        "step_round_trip_with_idle": percentiles(during["round_trips"]),
    }


def bench_deadline(endpoint: str, n_idle: int, hello_timeout_s: float) -> dict:
    """Time until the server has closed all ``n_idle`` idle connections."""
    t0 = time.perf_counter()
    with idle_connections(endpoint, n_idle) as socks:
        opened = time.perf_counter()
        deadline = opened + hello_timeout_s + 10
        held = still_open(socks)
        while held and time.perf_counter() < deadline:
            time.sleep(0.02)
            held = still_open(socks)
        done = time.perf_counter()
        trial = authenticated_trial(endpoint)
    return {
        "idle_connections": n_idle,
        "hello_timeout_s": hello_timeout_s,
        "all_closed": held == 0,
        "still_open_at_end": held,
        "closed_after_first_connect_s": done - t0,
        "closed_after_last_connect_s": done - opened,
        "authenticated_after": trials_summary([trial]),
    }


def _churn(endpoint: str, stop: object, made: object) -> None:
    """The churn attacker (its own process): idle connections as fast as it can."""
    from tmaze.serve import wire

    address = wire.parse_endpoint(endpoint)
    held: list[socket.socket] = []
    end = time.monotonic() + CHURN_MAX_S
    try:
        while not stop.is_set() and time.monotonic() < end:  # type: ignore[attr-defined]
            try:
                held.append(socket.create_connection(address, timeout=1))
            except OSError:
                continue
            made.value += 1  # type: ignore[attr-defined]
            if len(held) > CHURN_HOLD:
                held.pop(0).close()
    finally:
        for sock in held:
            sock.close()


def bench_churn(endpoint: str, trials: int) -> dict:
    """Authenticated trials while another process floods the server with connections."""
    ctx = multiprocessing.get_context("spawn")
    stop, made = ctx.Event(), ctx.Value("q", 0)
    attacker = ctx.Process(target=_churn, args=(endpoint, stop, made), daemon=True)
    attacker.start()
    try:
        start = time.monotonic()
        while made.value < 500 and time.monotonic() - start < 20:  # let the flood build up
            time.sleep(0.01)
        t0, n0 = time.perf_counter(), made.value
        runs = []
        for _ in range(trials):
            runs.append(authenticated_trial(endpoint))
            time.sleep(0.02)
        rate = (made.value - n0) / (time.perf_counter() - t0)
    finally:
        stop.set()
        attacker.join(CHURN_MAX_S + 10)
        if attacker.is_alive():
            attacker.kill()
    return {
        "attacker_connections": int(made.value),
        "attacker_connections_per_s": rate,
        "authenticated": trials_summary(runs),
    }


def bench_quota(endpoint: str) -> dict:
    """One connection opens sessions 100 at a time until the server refuses."""
    from tmaze.serve import RemoteError, connect

    with connect(endpoint, token=TOKEN) as client:
        quota = client.info.details.get("max_sessions_per_connection")
        opened, error = 0, None
        while opened < 100_000:
            try:
                client.open_sessions([0] * 100)
            except RemoteError as err:
                error = str(err)
                break
            opened += 100
        with connect(endpoint, token=TOKEN) as other:  # another connection is unaffected
            other.open(0).step(np.zeros(other.n_inputs))
    return {"quota": quota, "opened_before_refusal": opened, "error": error}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--idle", type=int, default=None, help="idle connections (1000)")
    parser.add_argument("--trials", type=int, default=20, help="authenticated connects")
    parser.add_argument("--steps", type=int, default=500, help="round trips timed per session")
    parser.add_argument("--output", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    n_idle = args.idle or (100 if args.quick else 1000)
    os.environ["TMAZE_SERVE_TOKEN"] = TOKEN  # the server process requires it
    # this process holds n_idle (+ the churn's are its own); the server as many again
    limits = raise_fd_limit(2 * n_idle + CHURN_HOLD + 256)

    from threadpoolctl import threadpool_limits

    from tmaze.app import compose_config
    from tmaze.models.store import save_controllers
    from tmaze.protocol import train_controllers

    threadpool_limits(1)
    cfg = compose_config("paper", QUICK_CELL if args.quick else CELL)
    results: dict = {
        "command": "python -m benchmarks.idle_clients" + (" --quick" if args.quick else ""),
        "machine": machine_info(),
        "config": {
            "controllers": f"{cfg.protocol.reservoirs} x {cfg.model.nodes.reservoir.units} units",
            "transport": "TCP, 127.0.0.1, wire protocol v1, token required",
            "idle_connections": n_idle,
            "trials": args.trials,
            "target_s": TARGET_S,
            "fd_limit": limits,
        },
    }
    print("training two controllers in process")
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    token = ("serve.require_token=true",)
    held_all = (
        "serve.max_connections=1100",
        "serve.max_pending_connections=1000",
        "serve.hello_timeout_s=60",
    )
    with tempfile.TemporaryDirectory(prefix="tmaze-idle-") as tmp:
        product = Path(tmp) / "controllers"
        save_controllers(controllers, cfg.model, product)
        sections = [
            ("held_default_limits", (), lambda e: bench_held(e, n_idle, args.trials, args.steps)),
            ("held_by_server", held_all, lambda e: bench_held(e, n_idle, args.trials, args.steps)),
            ("hello_deadline", (*held_all[:2], "serve.hello_timeout_s=2"), None),
            ("churn", (), lambda e: bench_churn(e, args.trials)),
            ("quota", (), bench_quota),
        ]
        for name, overrides, run in sections:
            print(f"{name} ({' '.join(overrides) or 'default limits'})")
            out = Path(tmp) / f"serve-{name}"
            with served(product, out, "batched", *token, *overrides) as (endpoint, stats):
                got = run(endpoint) if run is not None else bench_deadline(endpoint, n_idle, 2.0)
            got["server_overrides"] = list(overrides)
            got["server"] = {
                k: v
                for k, v in stats.items()
                if k.startswith(("connections", "hello", "error", "sessions_opened", "log"))
            }
            results[name] = got
            print("  " + json.dumps({k: v for k, v in got.items() if k != "server"}, default=str))
    with contextlib.suppress(OSError):
        results["machine"]["load_average_at_end"] = list(os.getloadavg())
    met = [results[s]["authenticated"].get("within_target") for s in ("held_default_limits",)]
    met += [results["held_by_server"]["authenticated"].get("within_target")]
    results["target"] = {
        "connect_open_step_within_s": TARGET_S,
        "with_idle_connections": n_idle,
        "met": all(bool(m) for m in met),
    }
    print(f"target: connect + open + step within {TARGET_S:g} s with {n_idle} idle connections:")
    print(f"  {'met' if results['target']['met'] else 'NOT met'}")
    if args.output is not None:
        args.output.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.output}")
    return results


if __name__ == "__main__":
    main()
