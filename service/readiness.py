"""Readiness: whether the service can do its work now, and systemd's watchdog fed from it.

``GET /api/ready`` answers 200 when every check passes and 503 naming the failed ones: the camera
process is alive (live booth), the worker (and the nightly scheduler, when one is configured)
runs, the database takes its write lock, and the data folder's disk has ``min_free_bytes`` free.
The container's HEALTHCHECK polls that route. Under systemd (``Type=notify``, ``WatchdogSec=``)
:func:`watchdog_loop` sends ``WATCHDOG=1`` only while the checks that a restart can mend pass:
a full disk makes the service unready but never restarts it (a restart frees no space, and other
systems would lose ``GET /api/extrinsics`` for nothing).
"""

from __future__ import annotations

import asyncio
import logging
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from cameras.capture import free_bytes
from service import systemd
from service.camera_process import camera_process_alive

if TYPE_CHECKING:  # the context composes this module's users: a run-time import would be a circle
    from service.context import ServiceContext

logger = logging.getLogger(__name__)
DATABASE_CHECK_TIMEOUT_S = 2.0  # a write lock not had within this is "not writable now" (publishes take ms)
WATCHDOG_PINGS_PER_INTERVAL = 2  # systemd's advice: notify at half the watchdog interval
WORKER_TASK = "worker"  # the names of the app's background tasks (service/app.py)
SCHEDULER_TASK = "nightly-scheduler"
GIB = 2**30


class CheckName(StrEnum):
    CAMERA_PROCESS = "camera_process"
    WORKER = "worker"
    SCHEDULER = "scheduler"
    DATABASE = "database"
    DISK = "disk"


@dataclass(frozen=True, slots=True)
class Check:
    """One readiness check: ``restart_mends`` says whether restarting the service can fix a failure."""

    name: CheckName
    ok: bool
    detail: str
    restart_mends: bool


@dataclass(frozen=True, slots=True)
class Readiness:
    checks: tuple[Check, ...]

    @property
    def ready(self) -> bool:
        return all(check.ok for check in self.checks)

    @property
    def alive(self) -> bool:
        """What the watchdog needs: every check a restart could mend passes."""
        return all(check.ok for check in self.checks if check.restart_mends)

    def summary(self) -> str:
        failed = [f"{check.name}: {check.detail}" for check in self.checks if not check.ok]
        return "ready" if not failed else "not ready: " + "; ".join(failed)


def _task_check(name: CheckName, tasks: Sequence[asyncio.Task[None]], task_name: str) -> Check:
    task = next((task for task in tasks if task.get_name() == task_name), None)
    if task is None:
        return Check(name, False, f"the {task_name} is not running", True)
    if task.done():
        error = None if task.cancelled() else task.exception()
        why = f"it stopped: {type(error).__name__}: {error}" if error is not None else "it stopped"
        return Check(name, False, f"the {task_name} is not running ({why})", True)
    return Check(name, True, f"the {task_name} is running", True)


def _camera_check(context: ServiceContext) -> Check:
    alive = camera_process_alive(context.backend)
    if alive is None:
        return Check(CheckName.CAMERA_PROCESS, True, f"the {context.backend.name} booth needs no camera process", True)
    if not alive:
        return Check(CheckName.CAMERA_PROCESS, False, "the camera process is not running (it is restarted on the "
                     "next camera request)", True)
    return Check(CheckName.CAMERA_PROCESS, True, "the camera process is running", True)


def _database_check(context: ServiceContext) -> Check:
    try:
        context.store.check_writable(DATABASE_CHECK_TIMEOUT_S)
    except sqlite3.Error as error:
        return Check(CheckName.DATABASE, False, f"the database cannot be written: {error}", True)
    return Check(CheckName.DATABASE, True, "the database is writable", True)


def _disk_check(context: ServiceContext) -> Check:
    needed = context.settings.min_free_bytes
    try:
        free = free_bytes(context.settings.data_dir)
    except OSError as error:
        return Check(CheckName.DISK, False, f"the data folder's free space cannot be read: {error}", False)
    detail = f"{free / GIB:.2f} GiB free, min_free_bytes asks for {needed / GIB:.2f} GiB"
    return Check(CheckName.DISK, free >= needed, detail, False)


def check_readiness(context: ServiceContext) -> Readiness:
    """Every readiness check, now (blocking: the database check may wait for the write lock)."""
    checks = [_camera_check(context), _task_check(CheckName.WORKER, context.tasks, WORKER_TASK)]
    if context.schedule is not None:
        checks.append(_task_check(CheckName.SCHEDULER, context.tasks, SCHEDULER_TASK))
    checks += [_database_check(context), _disk_check(context)]
    return Readiness(tuple(checks))


async def watchdog_loop(context: ServiceContext, interval_s: float, stop: asyncio.Event) -> None:
    """Feed systemd's watchdog every ``interval_s / 2`` while the service is alive, with its status.

    A check that hangs (the loop blocked, the database wedged) stops the pings too: systemd then
    restarts the service, which is what the watchdog is for.
    """
    period_s = interval_s / WATCHDOG_PINGS_PER_INTERVAL
    was_alive = True
    while not stop.is_set():
        readiness = await asyncio.to_thread(check_readiness, context)
        status = f"STATUS={readiness.summary()}"
        if readiness.alive:
            systemd.notify("WATCHDOG=1", status)
        else:
            systemd.notify(status)
            if was_alive:
                logger.error("watchdog pings stopped (systemd restarts the service): %s", readiness.summary())
        was_alive = readiness.alive
        try:
            await asyncio.wait_for(stop.wait(), timeout=period_s)
        except TimeoutError:
            continue
