"""Worker processes: every task's result comes back once, errors come back as errors."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tmaze.config import ConfigError
from tmaze.parallel import TaskPool, WorkerError, available_workers, run_unordered


def square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


def touch_after(path: str, seconds: float) -> str:
    time.sleep(seconds)
    Path(path).touch()
    return path


def fail_with(kind: str) -> None:
    if kind == "config":
        raise ConfigError("env.horizon", "got -1", "an int > 0")

    class Local(Exception):  # a class pickle cannot find: cannot travel as itself
        pass

    raise Local("boom")


@pytest.mark.parametrize("workers", [1, 2])
def test_every_result_comes_back_once_whatever_the_workers(workers: int) -> None:
    got = dict(run_unordered(square_and_pid, [(x,) for x in range(6)], workers))
    assert sorted(got) == list(range(6))
    assert [got[i][0] for i in range(6)] == [x * x for x in range(6)]
    pids = {pid for _, pid in got.values()}
    assert (pids == {os.getpid()}) == (workers == 1)  # 2 workers: not in this process


def test_a_worker_error_is_raised_here_as_itself_or_as_a_worker_error() -> None:
    with pytest.raises(ConfigError, match=r"env\.horizon: got -1") as err:
        list(run_unordered(fail_with, [("config",), ("config",)], 2))
    assert err.value.key == "env.horizon"
    assert "in a worker process" in str(err.value.__cause__)
    with pytest.raises(WorkerError, match="Local: boom"):
        list(run_unordered(fail_with, [("local",), ("local",)], 2))


def die_or_sleep(kind: str) -> str:
    if kind == "die":
        os.kill(os.getpid(), signal.SIGKILL)  # what the OOM killer or `kill -9` does
    time.sleep(30)
    return kind


def test_a_worker_that_dies_is_an_error_not_a_hang_and_stops_the_others() -> None:
    pool = TaskPool(die_or_sleep, [("sleep",), ("die",)], 2, names=["slow one", "doomed one"])
    workers = [p.pid for p in multiprocessing.active_children()]
    started = time.monotonic()
    with pytest.raises(WorkerError, match=r"worker process died .* with slow one, doomed one unf"):
        list(pool.results())
    assert time.monotonic() - started < 20  # the sleeping worker's 30 s were not waited for
    assert all(not Path(f"/proc/{pid}").exists() for pid in workers)


def test_available_workers_is_one_per_core_at_most_one_per_task() -> None:
    assert available_workers(3, 2) == 2
    assert available_workers(1, 8) == 1
    assert 1 <= available_workers(0, 8) <= 8


def test_a_started_pool_runs_before_its_results_are_asked_for(tmp_path):
    marks = [tmp_path / f"{i}.done" for i in range(3)]
    pool = TaskPool(touch_after, [(str(m), 0.0) for m in marks], 2)
    deadline = time.monotonic() + 60
    while not all(m.exists() for m in marks) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(m.exists() for m in marks)  # nobody has taken a result yet
    assert sorted(i for i, _ in pool.results()) == [0, 1, 2]


def test_cancel_stops_the_workers_and_refuses_results(tmp_path):
    marks = [tmp_path / f"{i}.done" for i in range(2)]
    pool = TaskPool(touch_after, [(str(m), 30.0) for m in marks], 2)
    workers = [p.pid for p in multiprocessing.active_children()]
    assert len(workers) == 2
    pool.cancel()
    pool.cancel()  # idempotent
    assert not any(m.exists() for m in marks)
    assert all(not Path(f"/proc/{pid}").exists() for pid in workers)
    with pytest.raises(RuntimeError, match="cancel"):
        list(pool.results())


def test_one_worker_runs_the_tasks_here_when_results_are_taken(tmp_path):
    mark = tmp_path / "here.done"
    pool = TaskPool(touch_after, [(str(mark), 0.0)], 1)
    assert not mark.exists()
    assert [i for i, _ in pool.results()] == [0]
    assert mark.exists()


_ESCAPE_SCRIPT = """
import atexit, os, sys, time
from pathlib import Path
from tmaze.parallel import TaskPool
from tmaze.tracking.runs import sigterm_raises

log, rounds = Path(sys.argv[1]), int(sys.argv[2])
atexit.register(lambda: open(log, "a").write(f"{os.getpid()}\\n"))  # every interpreter exit

def finish(marker):
    time.sleep(2)
    Path(marker).touch()

for r in range(rounds):
    with sigterm_raises():  # a stage's handler, active while its pool forks
        pool = TaskPool(finish, [(f"{log}.{r}.{i}",) for i in range(2)], 2)
        pool.cancel()  # SIGTERM to workers that may still be starting
"""


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="no fork")
def test_a_worker_terminated_while_starting_dies_and_never_runs_on(tmp_path):
    # Forked while a stage's SIGTERM handler (which raises) is installed, a worker that got
    # SIGTERM before installing its own handlers raised inside its copy of the parent: it
    # went on to run its task (or, at a worse moment, ran on as the parent, exit handlers
    # and all). Cancelled workers must die by the signal: no task finishes, and only the
    # parent exits through the interpreter.
    log = tmp_path / "exits.txt"
    proc = subprocess.run(
        [sys.executable, "-c", _ESCAPE_SCRIPT, str(log), "60"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    exits = log.read_text().split()
    assert len(exits) == 1, f"{len(exits)} interpreter exits: {proc.stderr[-2000:]}"
    finished = sorted(p.name for p in tmp_path.glob("exits.txt.*"))
    assert finished == [], f"cancelled tasks that ran to the end: {finished}"
