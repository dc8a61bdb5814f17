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


#: The signals a stage handles itself (SIGTERM raises, tmaze.tracking.runs.sigterm_raises),
#: held blocked from before the workers are forked until each has installed its own handlers.
_PARENT_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


def _init_worker() -> None:
    # Ctrl-C and SIGTERM are the parent's to handle (it ends the MLflow run and terminates
    # the pool); a handler inherited through fork must not act in a worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):  # delivered now, if one came in meanwhile: SIG_DFL
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _PARENT_SIGNALS)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def _block(signals: frozenset[int]) -> set[int] | None:
    """Block ``signals`` in this thread; the previous mask (None where there are no masks)."""
    if not hasattr(signal, "pthread_sigmask"):
        return None
    return set(signal.pthread_sigmask(signal.SIG_BLOCK, signals))


def _restore_mask(mask: set[int] | None) -> None:
    """Put back the mask :func:`_block` returned (a signal that came meanwhile is delivered)."""
    if mask is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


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
            # A forked worker starts with this process's SIGTERM handler, a stage's, which
            # raises. A SIGTERM that reached it before _init_worker (cancel() terminating a
            # worker still starting) would raise inside the copy of this process, which then
            # ran on as this process -- under pytest, a second session that deleted the
            # first's temporary folders at its exit. The signals stay blocked across the
            # forks (all made here: a fork pool launches its workers at the first submit)
            # and each worker unblocks them once its own handlers are in place.
            blocked = _block(_PARENT_SIGNALS)
            try:
                self._pool = concurrent.futures.ProcessPoolExecutor(
                    workers,
                    mp_context=multiprocessing.get_context(method),
                    initializer=_init_worker,
                )
                self._pending = [
                    self._pool.submit(_call, (i, fn, a)) for i, a in enumerate(self._tasks)
                ]
            finally:
                _restore_mask(blocked)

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
