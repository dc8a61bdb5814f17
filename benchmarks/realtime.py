"""Real-time control across processes: the controller server against the in-process engines.

    python -m benchmarks.realtime            # ~2-3 minutes on 2 cores
    python -m benchmarks.realtime --quick    # smoke run

It trains one paper cell's controllers in process (env A, 7 sensors, the paper's 500-unit
ESN, 10 reservoirs), writes them as a controllers product, and starts the real stage
``python -m pipelines.serve`` on them (a separate process, localhost, tracking off) — once
per section, so each section's server counters are its own. Then:

1. **One robot**: a simulated robot in this process drives closed-loop episodes through a
   session, one round trip per control step; the round-trip time of every step (after one
   warm-up episode) gives p50 / p90 / p99 / max, beside what the controller costs in process
   (reservoirpy ``Model.step`` and the batched engine on one robot, same inputs). The same
   again with both ends sleeping at once instead of polling 1 ms (``serve.busy_poll_s=0``), and
   with both ends ``SCHED_FIFO`` (``serve.realtime_priority``; where permitted): on a busy
   machine the default scheduler makes a woken process wait for a core now and then.
2. **300 robots, one client**: the cell's 300 test episodes with ``evaluator.engine=remote``
   (all robots in one STEP message per step) against the in-process batched engine, timed;
   the outcomes, commands and trajectories must be identical. The same 300 sessions then
   replay the recorded sensor vectors without the simulator (the server's throughput alone),
   and the server's own cost per step (its counters, read at SIGTERM) is set beside the
   in-process batched engine's ``step`` on the same vectors.

Results go to ``benchmarks/realtime.json`` with the machine. Every process runs BLAS on one
thread. Timings are the median of ``--repeats`` runs; the machine is shared, so compare the
figures measured in one run with each other.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported anywhere, and for the server process

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from benchmarks.closed_loop import (  # noqa: E402
    cell_description,
    compare,
    machine_info,
    robot_steps,
)

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent

CELL = ["env=A", "robot=sensors7", "tracking=off"]
QUICK_CELL = [*CELL, "protocol.reservoirs=2", "protocol.runs_per_reservoir=6"]
QUICK_CELL += ["demonstrator.n_demos=8", "model.nodes.reservoir.units=100"]

REALTIME_PRIORITY = 10  # SCHED_FIFO priority of the real-time one-robot section

TARGETS = {
    "one_robot_round_trip_p50_ms": 0.5,
    "one_robot_round_trip_p99_ms": 2.0,
    "many_robots_steps_per_s": 20_000,
}


@contextlib.contextmanager
def served(
    controllers_dir: Path, out: Path, engine: str, *overrides: str
) -> Iterator[tuple[str, dict]]:
    """``python -m pipelines.serve`` on ``controllers_dir`` (port 0, tracking off, then
    ``overrides``); yields its endpoint and, after SIGTERM on exit, a dict filled with its
    final counters (and ``log_lines``, the lines it logged). Its log goes to
    ``out/serve.log``, not a pipe this process would have to drain while it loads the server."""
    stats: dict = {}
    cmd = [
        sys.executable,
        "-m",
        "pipelines.serve",
        f"inputs.controllers={controllers_dir}",
        "tracking=off",
        "serve.port=0",
        f"serve.engine={engine}",
        f"hydra.run.dir={out}",
        *overrides,
    ]
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "serve.log"
    with open(log_path, "wb") as logfile:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=logfile)
        try:
            endpoint_file = out / "endpoint"
            deadline = time.monotonic() + 180
            while not endpoint_file.exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the server did not start: {log_path.read_text()[-2000:]}")
                time.sleep(0.05)
            yield endpoint_file.read_text().strip(), stats
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"server exited {proc.returncode}: {log_path.read_text()[-2000:]}")
    stats.update(json.loads((out / "serve_stats.json").read_text()))
    stats["log_lines"] = len(log_path.read_text().splitlines())


def percentiles(seconds: list[float] | np.ndarray) -> dict:
    """p50 / p90 / p99 / max / mean [ms] of durations [s]."""
    t = 1e3 * np.asarray(seconds)
    out = {f"p{q}_ms": float(np.percentile(t, q)) for q in (50, 90, 99)}
    out |= {"max_ms": float(t.max()), "mean_ms": float(t.mean()), "n": int(t.size)}
    return out | {"share_over_2ms": float((t > 2.0).mean())}


def median_of(runs: list[dict], key: str) -> float:
    return float(statistics.median(r[key] for r in runs))


def one_robot_episodes(session, cfg, episodes: int, seed: int) -> tuple[list[float], np.ndarray]:
    """Closed-loop episodes of one simulated robot driven through ``session``; the round-trip
    time [s] of every step after the first episode, and every sensor vector it sent."""
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.rng import generator
    from tmaze.sim.batch import BatchSim

    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    sim = BatchSim(env, robot, float(cfg.evaluator.sensor_noise))
    times, sent = [], []
    for j in range(episodes + 1):
        session.reset()
        obs = sim.reset(np.array([j % 2]), [generator(seed, "realtime", "one robot", j)])
        for _ in range(sim.n_steps):
            t0 = time.perf_counter()
            command = session.step(obs[0])
            dt = time.perf_counter() - t0
            if j > 0:
                times.append(dt)
                sent.append(obs[0])
            obs, _ = sim.step(command[None])
    return times, np.array(sent)


def in_process_step_times(controller, inputs: np.ndarray) -> dict:
    """What one robot's step costs in process on the same sensor vectors: reservoirpy's
    ``Model.step`` and the batched engine with a batch of one."""
    from tmaze.models.batched import compile_batched

    policy = compile_batched([controller])
    policy.reset(np.array([0]))
    controller.reset()
    ref, fast = [], []
    for u in inputs:
        t0 = time.perf_counter()
        controller.step(u)
        t1 = time.perf_counter()
        policy.step(u[None])
        t2 = time.perf_counter()
        ref.append(t1 - t0)
        fast.append(t2 - t1)
    return {"reference_model_step": percentiles(ref), "batched_one_robot": percentiles(fast)}


def bench_one_robot(
    endpoint: str, controllers, cfg, episodes: int, repeats: int, busy_poll_s: float | None = None
) -> dict:
    """One robot's round trips through ``endpoint`` (the client polls ``busy_poll_s``; None:
    the client's default)."""
    from tmaze.serve import connect
    from tmaze.serve.client import DEFAULT_BUSY_POLL_S

    busy_poll_s = DEFAULT_BUSY_POLL_S if busy_poll_s is None else busy_poll_s
    runs, sent = [], None
    with connect(endpoint, busy_poll_s=busy_poll_s) as server:
        session = server.open(0)
        for r in range(repeats):
            times, sent = one_robot_episodes(session, cfg, episodes, seed=r)
            runs.append(percentiles(times))
    local = in_process_step_times(controllers[0], sent)
    keys = ("p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms", "share_over_2ms")
    summary = {k: median_of(runs, k) for k in keys}
    return {
        "episodes_per_repeat": episodes,
        "steps_per_repeat": runs[0]["n"],
        "round_trip": summary,
        "round_trip_repeats": runs,
        "in_process": local,
        "transport_overhead_p50_ms": summary["p50_ms"] - local["reference_model_step"]["p50_ms"],
    }


def bench_one_robot_realtime(
    product: Path, out: Path, engine: str, controllers, cfg, episodes: int, repeats: int
) -> dict:
    """The one-robot round trips with the server and this process (the robot) both
    ``SCHED_FIFO`` (``serve.realtime_priority``), where this machine permits it."""
    from tmaze.serve import set_realtime_priority
    from tmaze.serve.priority import realtime_permitted

    if not realtime_permitted(REALTIME_PRIORITY):
        return {"permitted": False}
    option = f"serve.realtime_priority={REALTIME_PRIORITY}"
    with served(product, out, engine, option) as (endpoint, stats):
        set_realtime_priority(REALTIME_PRIORITY)
        try:
            rt = bench_one_robot(endpoint, controllers, cfg, episodes, repeats)
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return {
        "permitted": True,
        "priority": REALTIME_PRIORITY,
        "round_trip": rt["round_trip"],
        "round_trip_repeats": rt["round_trip_repeats"],
        "server": stats,
    }


def bench_many_robots(endpoint: str, controllers, cfg, repeats: int, engine_kind: str) -> dict:
    """The cell's episodes, remote against in-process batched; then a replay without the
    simulator, remote against the in-process batched engine's step and the server's session
    engine's step alone."""
    from tmaze.models.batched import compile_batched
    from tmaze.protocol import evaluate_controllers
    from tmaze.serve import connect
    from tmaze.serve.engine import make_engine

    def run(engine: str, those):
        cfg.evaluator.engine = engine
        t0 = time.perf_counter()
        res = evaluate_controllers(cfg, those, progress=False)
        return res, time.perf_counter() - t0

    out: dict = {}
    with connect(endpoint) as server:
        remote_runs = [run("remote", server.controllers()) for _ in range(repeats)]
        local_runs = [run("batched", controllers) for _ in range(repeats)]
        remote, local = remote_runs[-1][0], local_runs[-1][0]
        steps = robot_steps(remote)
        rate = lambda runs: steps / statistics.median(t for _, t in runs)  # noqa: E731
        out["closed_loop"] = {
            "episodes": len(remote.outcome),
            "robot_steps": steps,
            "remote_robot_steps_per_s": rate(remote_runs),
            "batched_in_process_robot_steps_per_s": rate(local_runs),
            "remote_seconds": [t for _, t in remote_runs],
            "batched_seconds": [t for _, t in local_runs],
            "agreement_remote_vs_batched": compare(remote, local),
            "identical_arrays": all(
                np.array_equal(v, getattr(local, k), equal_nan=v.dtype.kind == "f")
                for k, v in vars(remote).items()
                if isinstance(v, np.ndarray)
            ),
        }
        # replay: the same sensor vectors, no simulator in the loop
        inputs, index = remote.inputs, remote.controller
        policy = server.policy()
        trips = []
        for _ in range(repeats):
            policy.reset(index)
            for t in range(inputs.shape[1]):
                t0 = time.perf_counter()
                policy.step(inputs[:, t])
                trips.append(time.perf_counter() - t0)
    fast = compile_batched(controllers)
    local_steps = []
    for _ in range(repeats):
        fast.reset(index)
        for t in range(inputs.shape[1]):
            t0 = time.perf_counter()
            fast.step(inputs[:, t])
            local_steps.append(time.perf_counter() - t0)
    # the server's own engine in process: the same session engine, sessions opened one by
    # one in the same order as the server's (so the same state layout), no sockets
    engine = make_engine(controllers, engine_kind)
    sessions = np.array([engine.open(int(c)) for c in index])
    pool_steps = []
    for _ in range(repeats):
        for s in sessions.tolist():
            engine.reset(s)
        for t in range(inputs.shape[1]):
            t0 = time.perf_counter()
            engine.step(sessions, inputs[:, t])
            pool_steps.append(time.perf_counter() - t0)
    n = inputs.shape[0]
    out["replay"] = {
        "robots": int(n),
        "remote_round_trip": percentiles(trips),
        "remote_robot_steps_per_s": n / float(np.median(trips)),
        "batched_in_process_step": percentiles(local_steps),
        "batched_in_process_robot_steps_per_s": n / float(np.median(local_steps)),
        "session_engine_in_process_step": percentiles(pool_steps),
        "session_engine": engine.name,
    }
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--engine", default="batched", help="the server's serve.engine")
    parser.add_argument("--output", type=Path, default=HERE / "realtime.json")
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    episodes = 4 if args.quick else 30

    threadpool_limits(1)
    from tmaze.app import compose_config
    from tmaze.models.store import save_controllers
    from tmaze.protocol import train_controllers

    cfg = compose_config("paper", QUICK_CELL if args.quick else CELL)
    results: dict = {
        "command": "python -m benchmarks.realtime" + (" --quick" if args.quick else ""),
        "machine": machine_info(),
        "config": {
            **cell_description(cfg),
            "server_engine": args.engine,
            "transport": "TCP, localhost, wire protocol v1",
            "repeats": repeats,
        },
    }
    print("training the cell's controllers in process")
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    with tempfile.TemporaryDirectory(prefix="tmaze-realtime-") as tmp:
        product = Path(tmp) / "controllers"
        save_controllers(controllers, cfg.model, product)
        print("one robot, round trip per control step")
        with served(product, Path(tmp) / "serve-one", args.engine) as (endpoint, stats):
            one = bench_one_robot(endpoint, controllers, cfg, episodes, repeats)
        one["server"] = stats
        results["one_robot"] = one
        # the same with both ends sleeping at once (serve.busy_poll_s=0): better only where
        # more processes want the cores than there are (docs/serve.md)
        sleep = ("serve.busy_poll_s=0",)
        with served(product, Path(tmp) / "serve-sleep", args.engine, *sleep) as (endpoint, stats):
            sleeping = bench_one_robot(endpoint, controllers, cfg, episodes, repeats, 0.0)
        results["one_robot_sleeping"] = {
            "busy_poll_s": 0.0,
            "round_trip": sleeping["round_trip"],
            "round_trip_repeats": sleeping["round_trip_repeats"],
            "server": stats,
        }
        results["one_robot_realtime"] = bench_one_robot_realtime(
            product, Path(tmp) / "serve-rt", args.engine, controllers, cfg, episodes, repeats
        )
        rt = one["round_trip"]
        ref = one["in_process"]["reference_model_step"]
        print(
            f"  round trip p50 {rt['p50_ms']:.3f} ms, p99 {rt['p99_ms']:.3f} ms"
            f" (in process, same inputs: Model.step p50 {ref['p50_ms']:.3f} ms,"
            f" p99 {ref['p99_ms']:.3f} ms)"
        )
        st = results["one_robot_sleeping"]["round_trip"]
        print(f"  both ends sleeping at once: p50 {st['p50_ms']:.3f} ms, p99 {st['p99_ms']:.3f} ms")
        if results["one_robot_realtime"]["permitted"]:
            ft = results["one_robot_realtime"]["round_trip"]
            print(f"  both ends SCHED_FIFO: p50 {ft['p50_ms']:.3f} ms, p99 {ft['p99_ms']:.3f} ms")
        print(f"{len(controllers)} controllers x {cfg.protocol.runs_per_reservoir} robots")
        with served(product, Path(tmp) / "serve-many", args.engine) as (endpoint, stats):
            many = bench_many_robots(endpoint, controllers, cfg, repeats, args.engine)
        many["server"] = stats
        results["many_robots"] = many
    cl, rp = many["closed_loop"], many["replay"]
    server = many["server"]
    many["server_cost_per_step"] = {
        "robots_per_step": rp["robots"],
        "server_latency_p50_ms": server.get("latency_p50_ms"),
        "server_engine_mean_ms": server.get("engine_mean_ms"),
        "server_engine_per_robot_step_us": server.get("engine_per_robot_step_us"),
        "session_engine_in_process_step_p50_ms": rp["session_engine_in_process_step"]["p50_ms"],
        "batched_in_process_step_p50_ms": rp["batched_in_process_step"]["p50_ms"],
        "batched_in_process_per_robot_step_us": 1e6 / rp["batched_in_process_robot_steps_per_s"],
        "client_round_trip_p50_ms": rp["remote_round_trip"]["p50_ms"],
    }
    print(
        f"  closed loop: remote {cl['remote_robot_steps_per_s']:.0f} robot-steps/s, in process"
        f" batched {cl['batched_in_process_robot_steps_per_s']:.0f}; identical arrays"
        f" {cl['identical_arrays']}"
    )
    sc = many["server_cost_per_step"]
    print(
        f"  per step of {rp['robots']} robots: server engine {sc['server_engine_mean_ms']:.2f} ms"
        f" (request p50 {sc['server_latency_p50_ms']:.2f} ms); in process: the same session"
        f" engine {sc['session_engine_in_process_step_p50_ms']:.2f} ms, batched policy"
        f" {sc['batched_in_process_step_p50_ms']:.2f} ms; client round trip"
        f" {sc['client_round_trip_p50_ms']:.2f} ms"
    )
    results["targets"] = {
        "one_robot_round_trip_p50_ms": {
            "target": TARGETS["one_robot_round_trip_p50_ms"],
            "measured": rt["p50_ms"],
            "met": rt["p50_ms"] <= TARGETS["one_robot_round_trip_p50_ms"],
        },
        "one_robot_round_trip_p99_ms": {
            "target": TARGETS["one_robot_round_trip_p99_ms"],
            "measured": rt["p99_ms"],
            "met": rt["p99_ms"] <= TARGETS["one_robot_round_trip_p99_ms"],
        },
        "many_robots_steps_per_s": {
            "target": TARGETS["many_robots_steps_per_s"],
            "measured": cl["remote_robot_steps_per_s"],
            "met": cl["remote_robot_steps_per_s"] >= TARGETS["many_robots_steps_per_s"],
        },
        "many_robots_same_outcomes": {"met": bool(cl["identical_arrays"])},
    }
    if results["one_robot_realtime"]["permitted"]:  # the same targets, both ends SCHED_FIFO
        fifo = results["one_robot_realtime"]["round_trip"]
        for name, key in [("p50", "p50_ms"), ("p99", "p99_ms")]:
            target = results["targets"][f"one_robot_round_trip_{name}_ms"]
            target["measured_realtime"] = fifo[key]
            target["met_realtime"] = fifo[key] <= target["target"]
    for name, t in results["targets"].items():
        note = ""
        if "met_realtime" in t:
            note = f" ({'met' if t['met_realtime'] else 'NOT met'} with SCHED_FIFO)"
        print(f"  target {name}: {'met' if t['met'] else 'NOT met'}{note}")
    with contextlib.suppress(OSError):
        results["machine"]["load_average_at_end"] = list(os.getloadavg())
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.output}")
    return results


if __name__ == "__main__":
    main()
