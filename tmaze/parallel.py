"""Run independent pieces of a stage in worker processes (the machine's cores).

The paper protocol's (env, sensors) pairs share nothing but the composed config, so they can
run side by side. Results do not depend on the number of workers: every random stream is
keyed by what it is for (:mod:`tmaze.rng`), each worker keeps BLAS at one thread like the
stages do, and reservoirpy draws the same weights in any process (its spectral radius comes
from ARPACK with a fixed start vector).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import pickle
import signal
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

R = TypeVar("R")


def available_workers(requested: int, tasks: int) -> int:
    """Worker processes to use: ``requested`` (0 = one per core), at most one per task."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    wanted = requested if requested > 0 else (cores or 1)
    return max(1, min(wanted, tasks))


def _init_worker() -> None:
    # Ctrl-C and SIGTERM are the parent's to handle (it ends the MLflow run and terminates
    # the pool); a handler inherited through fork must not act in a worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


class WorkerError(RuntimeError):
    """An exception of a worker process that could not be sent back as itself."""


def _call(job: tuple[int, Callable[..., Any], tuple]) -> tuple[int, Any, Exception | None, str]:
    index, fn, args = job
    try:
        return index, fn(*args), None, ""
    except Exception as exc:
        trace = traceback.format_exc()
        try:  # an exception that does not survive pickling would hang or garble the pool
            pickle.loads(pickle.dumps(exc))
        except Exception:
            exc = WorkerError(f"{type(exc).__name__}: {exc}")
        return index, None, exc, trace


class TaskPool:
    """``fn`` over ``tasks`` in worker processes: started here, results taken later.

    A caller can start the work, do something else (open an MLflow store, say) while the
    workers run, then take the results, or :meth:`cancel` them. With one worker (or one
    task) nothing starts here: :meth:`results` runs the tasks in this process, in order.

    Parameters
    ----------
    fn : callable
        A module-level function (it is sent to the workers by reference).
    tasks : sequence of tuple
        Arguments of each call, in the order they should start (longest first balances
        the workers best).
    workers : int
        Processes; 1 runs every task here, in order.
    names : sequence of str, optional
        What each task is (``"A sensors7"``), for the error of a worker that dies.
    """

    def __init__(
        self,
        fn: Callable[..., R],
        tasks: Sequence[tuple],
        workers: int,
        names: Sequence[str] | None = None,
    ) -> None:
        self._fn, self._tasks = fn, list(tasks)
        self._names = list(names) if names is not None else [f"task {i}" for i in range(len(tasks))]
        self._pool: Any = None
        self._pending: list[concurrent.futures.Future] = []
        self._here = workers <= 1 or len(self._tasks) <= 1
        if not self._here:
            # fork: the workers start with this process's imports and configs, in milliseconds.
            # An executor, not a multiprocessing.Pool: a worker that dies (SIGKILL, out of
            # memory) breaks it and every pending result raises, where a Pool waits forever.
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            self._pool = concurrent.futures.ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context(method),
                initializer=_init_worker,
            )
            self._pending = [
                self._pool.submit(_call, (i, fn, a)) for i, a in enumerate(self._tasks)
            ]

    def results(self) -> Iterator[tuple[int, R]]:
        """Yield ``(i, fn(*tasks[i]))`` for every task, as each finishes.

        Raises
        ------
        Exception
            The first exception of any task, after the other workers are stopped.
        """
        if self._here:
            for i, args in enumerate(self._tasks):
                yield i, self._fn(*args)
            return
        if self._pool is None:
            raise RuntimeError("TaskPool.results after cancel")
        finished: set[int] = set()
        try:
            for future in concurrent.futures.as_completed(self._pending):
                try:
                    i, result, error, trace = future.result()
                except BrokenProcessPool:
                    unfinished = [n for k, n in enumerate(self._names) if k not in finished]
                    raise WorkerError(
                        "a worker process died (killed by a signal or out of memory) with "
                        f"{', '.join(unfinished)} unfinished; the other workers were stopped"
                    ) from None
                if error is not None:
                    raise error from WorkerError(f"in a worker process:\n{trace}")
                finished.add(i)
                yield i, result
        finally:
            self.cancel()

    def cancel(self) -> None:
        """Stop the workers (whatever they are doing) and wait for them; idempotent."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            # the executor only cancels tasks that have not started: end the running ones too
            processes = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.terminate()
            for process in processes:
                process.join()
            pool.shutdown(wait=True)


def run_unordered(
    fn: Callable[..., R], tasks: Sequence[tuple], workers: int
) -> Iterator[tuple[int, R]]:
    """Yield ``(i, fn(*tasks[i]))`` for every task, as each finishes (a :class:`TaskPool`
    started and drained at once).

    Raises
    ------
    Exception
        The first exception of any task, after the other workers are stopped.
    """
    pool = TaskPool(fn, tasks, workers)
    try:
        yield from pool.results()
    finally:
        pool.cancel()
