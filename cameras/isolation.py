"""Run work that touches librealsense in worker processes, so a crash costs a retry, not the caller.

pyrealsense2 playback segfaults on roughly one file in 750 on these machines, and spins forever on
some damaged ones (``cameras.playback.load_playback_device`` then ends the worker); a crashed worker
breaks its whole pool, so the tasks that were in flight are retried, one at a time, in a fresh pool.
"""

from __future__ import annotations

import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

Result = TypeVar("Result")
# Spawned children read these at start. Workers already run one per core; a multi-threaded BLAS in
# each oversubscribes the cores and stalls (a cube fit went from 12 ms to 350 ms under load). numpy
# asks for transparent huge pages on large arrays, and with on-demand compaction the kernel time that
# costs grows under load: the global refinement of the standard set took 10.3-12.5 s with them and
# 9.0-10.1 s without, beside two busy processes.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMPY_MADVISE_HUGEPAGE": "0"}


class WorkerCrashedError(RuntimeError):
    """The worker process running a task died twice (in company, then alone) instead of returning."""


def run_isolated(
    executor: Callable[[], ProcessPoolExecutor],
    discard: Callable[[], None],
    function: Callable[..., Any],
    tasks: Sequence[tuple[Any, ...]],
    workers: int,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(task index, result or exception)`` as each ``function(*task)`` finishes.

    At most ``workers`` tasks are in flight in ``executor()``'s pool, so a crash implicates only
    those: a worker's crash breaks the whole pool, which is ``discard()``-ed, and the tasks that
    were in flight are tried again one at a time, alone. A task that crashes alone too gets a
    ``WorkerCrashedError``; a neighbour that only shared the broken pool is simply run again, and
    tasks still queued were never at risk (two damaged files in one batch cost their own reads).
    """
    queue: deque[tuple[int, bool]] = deque((index, False) for index in range(len(tasks)))  # (task, suspect)
    in_flight: dict[Future[Any], tuple[int, bool]] = {}
    while queue or in_flight:
        pool = executor()
        while queue and len(in_flight) < max(1, workers) and not (in_flight and queue[0][1]):
            index, suspect = queue.popleft()
            in_flight[pool.submit(function, *tasks[index])] = (index, suspect)
            if suspect:
                break  # a suspect runs alone
        done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
        if any(isinstance(future.exception(), BrokenProcessPool) for future in done):
            done, _ = wait(in_flight)  # the pool is broken: every task in it ends now
            discard()
        for future in done:
            index, suspect = in_flight.pop(future)
            error = future.exception()
            if not isinstance(error, BrokenProcessPool):
                yield index, error if error is not None else future.result()  # a failed task is data
            elif suspect:
                yield index, WorkerCrashedError(f"the worker process crashed twice running task {tasks[index]!r}")
            else:
                queue.appendleft((index, True))


class IsolatedPool:
    """Spawned worker processes kept for many calls; a task whose worker crashed is retried once, alone."""

    def __init__(self, workers: int) -> None:
        self._workers = max(1, workers)
        self._pool: ProcessPoolExecutor | None = None

    def run(self, function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> Iterator[tuple[int, Any]]:
        """Yield ``(task index, result or exception)`` as each task finishes (``cameras.isolation.run_isolated``)."""
        yield from run_isolated(self._executor, self.shutdown, function, tasks, self._workers)

    def map(self, function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]],
            progress: Callable[[int, int], None] | None = None) -> list[Any]:
        """Every task's result or exception, in task order (see :meth:`run`); ``progress(done,
        total)`` is called as tasks finish."""
        results: dict[int, Any] = {}
        for index, result in self.run(function, tasks):
            results[index] = result
            if progress is not None:
                progress(len(results), len(tasks))
        return [results[index] for index in range(len(tasks))]

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            for name, value in WORKER_ENV.items():
                os.environ.setdefault(name, value)
            context = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
            self._pool = ProcessPoolExecutor(max_workers=self._workers, mp_context=context)
        return self._pool

    def shutdown(self, wait: bool = True) -> None:
        """Stop the workers (``wait``: for the tasks in flight); the next task starts new ones."""
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None


def map_isolated(
    function: Callable[..., Result],
    tasks: Sequence[tuple[Any, ...]],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[Result | BaseException]:
    """``function(*task)`` for every task in ``workers`` spawned processes, results in task order.

    An exception raised by ``function`` is returned in its task's place; a task whose process
    crashed twice (in company, then alone) gets a ``WorkerCrashedError``. ``progress(done, total)``
    is called as tasks finish. The processes live for this call only (see :class:`IsolatedPool`).
    """
    pool = IsolatedPool(workers)
    try:
        results = pool.map(function, tasks, progress)
    except BaseException:
        pool.shutdown(wait=False)  # a cancelled job or an interrupt must not wait for the tasks in flight
        raise
    pool.shutdown()
    return results
