"""Where the seconds of one ``python -m pipelines.paper`` go, measured on the real stage.

    python -m benchmarks.phases [overrides ...]                # prints one JSON object
    python -m benchmarks.phases --critical-path [overrides ...]

Runs the paper stage exactly as ``python -m pipelines.paper <overrides>`` does, in this one
process (``protocol.workers=1`` is appended so every phase runs here), with a timer around
the functions that make up each phase: imports, Hydra and the composition of the cells,
the parts of training, the closed loop, figures and episode files, and MLflow logging
(``tmaze.tracking``'s entry points and the stage's logging callback). ``other`` is what no
timer covers (Hydra's job set-up, opening and closing the MLflow run, Python start-up).
Each phase gets wall and CPU seconds of this single-threaded process: on a quiet machine
they agree (but for I/O waits); under load the CPU seconds are the steadier figure. In a
normal run the middle phases are shared among the workers.

``--critical-path`` instead runs the stage as it is normally run (its worker processes) and
measures CPU seconds per process: this process before the pool starts, during it (opening
the MLflow run, which the pairs' workers overlap, and logging finished pairs) and after it, and every worker's share of the (env, sensors) pairs. On a
machine whose cores are free, the wall of the run is about ``serial + pool + tail`` with
``pool = max(slowest worker, (workers + during) / cores)``: a figure that does not depend
on what else the machine is doing, unlike the wall measured under load.
"""

from __future__ import annotations

import time

START = time.perf_counter()

import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from typing import Any  # noqa: E402

PHASES = (
    "imports",
    "composition",
    "demonstrations",
    "reservoir init (spectral radius)",
    "training features",
    "ridge fits",
    "closed loop",
    "figures",
    "episode files and tables",
    "logging: configure (import mlflow, open the store)",
    "logging: stage run (open, config params, close)",
    "logging: nested cell runs",
    "logging: controllers as pyfunc models",
    "logging: metrics, params, tags",
    "logging: artifacts and tables",
    "other",
)


def _clocks() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


class Timers:
    """Exclusive wall and CPU time per phase: a phase entered inside another one stops the
    outer phase's clocks, so the phases add up to the whole run."""

    def __init__(self) -> None:
        self.wall = dict.fromkeys(PHASES, 0.0)
        self.cpu = dict.fromkeys(PHASES, 0.0)
        self._stack: list[tuple[str, tuple[float, float]]] = []

    def _charge(self, name: str, since: tuple[float, float], now: tuple[float, float]) -> None:
        self.wall[name] += now[0] - since[0]
        self.cpu[name] += now[1] - since[1]

    @contextmanager
    def phase(self, name: str):
        now = _clocks()
        if self._stack:
            self._charge(*self._stack[-1], now)
        self._stack.append((name, now))
        try:
            yield
        finally:
            now = _clocks()
            self._charge(*self._stack.pop(), now)
            if self._stack:
                self._stack[-1] = (self._stack[-1][0], now)

    def wrap(self, owner: Any, attribute: str, name: str) -> None:
        """Time every call of ``owner.attribute`` (a function or method) as ``name``."""
        original: Callable = getattr(owner, attribute)

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.phase(name):
                return original(*args, **kwargs)

        setattr(owner, attribute, timed)

    def wrap_context(self, owner: Any, attribute: str, name: str) -> None:
        """Time entering and leaving the context managers ``owner.attribute`` returns
        (the body of the ``with`` is the caller's phase)."""
        original: Callable = getattr(owner, attribute)
        timers = self

        class Timed:
            def __init__(self, manager: Any) -> None:
                self.manager = manager

            def __enter__(self) -> Any:
                with timers.phase(name):
                    return self.manager.__enter__()

            def __exit__(self, *exc: Any) -> Any:
                with timers.phase(name):
                    return self.manager.__exit__(*exc)

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            return Timed(original(*args, **kwargs))

        setattr(owner, attribute, timed)


def _cpu() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


_RUN_PAIR: Callable | None = None  # the stage's own run_pair, while critical_path times it


def _timed_pair(*args: Any) -> Any:
    """``tmaze.stages.run_pair`` and the CPU seconds it took in its worker (module-level:
    the pool sends it to the workers by name)."""
    import os

    before = _cpu()
    outcome = _RUN_PAIR(*args)
    # travels back with the pair's result (cells are plain dicts), removed before the tables
    outcome.cells[0]["_benchmark_cpu"] = (os.getpid(), _cpu() - before)
    return outcome


def critical_path(overrides: list[str]) -> dict:
    """CPU seconds of the paper stage per process, run with its workers."""
    import pipelines.paper
    from tmaze import stages

    global _RUN_PAIR
    _RUN_PAIR = stages.run_pair
    marks: dict[str, float] = {}

    class TimedPool(stages.TaskPool):
        """The pool, with this process's CPU seconds when it starts and when it is drained."""

        def __init__(self, *args: Any) -> None:
            marks["serial_s"] = _cpu()
            super().__init__(*args)

        def results(self) -> Any:
            yield from super().results()
            marks["pool_done_s"] = _cpu()

    workers: dict[int, float] = {}
    write_tables = stages.write_tables

    def untagged(cells: list[dict], out: Any) -> Any:
        for cell in cells:
            if "_benchmark_cpu" in cell:
                pid, seconds = cell.pop("_benchmark_cpu")
                workers[pid] = workers.get(pid, 0.0) + seconds
        return write_tables(cells, out)

    stages.run_pair, stages.TaskPool, stages.write_tables = _timed_pair, TimedPool, untagged
    sys.argv = ["pipelines.paper", *overrides]
    pipelines.paper.main()
    from tmaze.parallel import available_workers

    tail = _cpu() - marks["pool_done_s"]
    during = marks["pool_done_s"] - marks["serial_s"]  # e.g. MLflow logging of finished pairs
    cores = available_workers(0, 1 << 10)
    # the pool lasts as long as its slowest worker, or longer when this process's own work
    # during it (logging) and the workers' together exceed the cores
    pool = max(max(workers.values(), default=0.0), (sum(workers.values()) + during) / cores)
    return {
        "command": "python -m benchmarks.phases --critical-path " + " ".join(overrides),
        "serial_cpu_s": marks["serial_s"],
        "worker_cpu_s": sorted(workers.values(), reverse=True),
        "parent_during_pool_cpu_s": during,
        "tail_cpu_s": tail,
        "cores": cores,
        "critical_path_cpu_s": marks["serial_s"] + pool + tail,
        "wall_s": time.perf_counter() - START,
    }


def main(argv: list[str] | None = None) -> dict:
    overrides = list(sys.argv[1:] if argv is None else argv)
    if overrides[:1] == ["--critical-path"]:
        result = critical_path(overrides[1:])
        print(json.dumps(result))
        return result
    timers = Timers()
    with timers.phase("imports"):
        from reservoirpy import Model
        from reservoirpy.nodes import Ridge

        import pipelines.paper
        from tmaze import protocol, stages, tracking, train
    t = timers.wrap
    t(stages, "compose_pair", "composition")
    t(protocol, "collect_demonstration_sets", "demonstrations")
    t(Model, "initialize", "reservoir init (spectral radius)")
    t(train, "collect_states", "training features")
    t(Ridge, "fit", "ridge fits")
    t(stages, "evaluate_controllers", "closed loop")
    t(stages, "plot_episode_of", "figures")
    t(stages, "plot_final_positions", "figures")
    t(stages, "save_episodes", "episode files and tables")
    t(stages, "write_tables", "episode files and tables")
    t(tracking, "configure", "logging: configure (import mlflow, open the store)")
    timers.wrap_context(tracking, "stage_run", "logging: stage run (open, config params, close)")
    timers.wrap_context(tracking.StageRun, "nested", "logging: nested cell runs")
    t(tracking.StageRun, "log_controllers", "logging: controllers as pyfunc models")
    t(tracking.StageRun, "log_product", "logging: artifacts and tables")
    t(tracking.StageRun, "log_datasets", "logging: metrics, params, tags")
    for name in ("log_metrics", "log_params", "set_tags"):
        t(tracking.StageRun, name, "logging: metrics, params, tags")
    for name in ("log_artifacts", "log_table"):
        t(tracking.StageRun, name, "logging: artifacts and tables")
    sys.argv = ["pipelines.paper", *overrides, "protocol.workers=1"]
    with timers.phase("other"):
        try:
            pipelines.paper.main()
        except SystemExit as stop:
            if stop.code not in (0, None):
                raise
    result = {
        "command": "python -m benchmarks.phases " + " ".join(overrides),
        "overrides": overrides,
        "wall_s": time.perf_counter() - START,
        "cpu_s": time.process_time(),
        "phases_wall_s": timers.wall,
        "phases_cpu_s": timers.cpu,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
