"""Run work that touches librealsense in worker processes, so a crash costs a retry, not the caller.

pyrealsense2 playback segfaults on roughly one file in 750 on these machines; a crashed worker
breaks its whole pool, so the tasks that were in flight are retried once in a fresh pool.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

Result = TypeVar("Result")
ATTEMPTS = 2  # a task whose worker crashed is tried once more
# Workers already run one per core; a multi-threaded BLAS in each oversubscribes the cores and
# stalls (a cube fit went from 12 ms to 350 ms under load). Spawned children read these at start.
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class WorkerCrashedError(RuntimeError):
    """The worker process running a task died (twice) instead of returning."""


def _collect(futures: dict[Future[Any], int], results: dict[int, Any], crashed: list[int], total: int,
             progress: Callable[[int, int], None] | None) -> None:
    for future in as_completed(futures):
        index = futures[future]
        try:
            results[index] = future.result()
        except BrokenProcessPool:
            crashed.append(index)
            continue
        except Exception as error:  # a failed task is data, the batch goes on
            results[index] = error
        if progress is not None:
            progress(len(results), total)


def map_isolated(
    function: Callable[..., Result],
    tasks: Sequence[tuple[Any, ...]],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[Result | BaseException]:
    """``function(*task)`` for every task in ``workers`` spawned processes, results in task order.

    An exception raised by ``function`` is returned in its task's place; a task whose process
    crashed twice gets a ``WorkerCrashedError``. ``progress(done, total)`` is called as tasks finish.
    """
    results: dict[int, Result | BaseException] = {}
    pending = list(range(len(tasks)))
    context = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
    for name, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(name, value)
    for _attempt in range(ATTEMPTS):
        if not pending:
            break
        crashed: list[int] = []
        with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=context) as pool:
            futures: dict[Future[Result], int] = {pool.submit(function, *tasks[i]): i for i in pending}
            try:
                _collect(futures, results, crashed, len(tasks), progress)
            except BaseException:
                # a cancelled job or an interrupt must not wait for every queued task to run
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        pending = sorted(crashed)
    for index in pending:
        results[index] = WorkerCrashedError(f"the worker process crashed twice running task {tasks[index]!r}")
        if progress is not None:
            progress(len(results), len(tasks))
    return [results[i] for i in range(len(tasks))]
