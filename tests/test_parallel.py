"""Worker processes: every task's result comes back once, errors come back as errors."""

from __future__ import annotations

import os

import pytest

from tmaze.config import ConfigError
from tmaze.parallel import WorkerError, available_workers, run_unordered


def square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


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


def test_available_workers_is_one_per_core_at_most_one_per_task() -> None:
    assert available_workers(3, 2) == 2
    assert available_workers(1, 8) == 1
    assert 1 <= available_workers(0, 8) <= 8
