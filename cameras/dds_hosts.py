"""Which machine serves each DDS camera: the ``host`` a ``booth camera-host`` announces in its devices' info.

librealsense lists DDS devices with their serial, name and firmware, but its camera_info carries none of
the device-info message's other keys, so the serving host's name (``cameras.dds.DEVICE_INFO_HOST_KEY``)
is read with pyrealdds' own device watcher. That watcher cannot share a process with a librealsense
context on DDS: measured with pyrealsense2 2.59, whichever of the two starts first gets the devices and
the other never lists them. So :class:`HostWatcher` runs the watcher in a small spawned process of its
own (pyrealdds only, no librealsense context) that sends what it sees over a pipe whenever it changes,
and starts it again when it dies. A device whose info names no host (Intel's ``rs-dds-adapter``) is
reported with ``host == ""``; a device that went away keeps its last host, marked offline, so a lost
host's cameras are still named.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from cameras.dds import DEVICE_INFO_HOST_KEY, check_domain

log = logging.getLogger(__name__)

SEND_EVERY_S = 2.0  # the watcher process sends its view this often even when nothing changed (a heartbeat)
RESTART_AFTER_S = 5.0  # a watcher process that died is started again after this long
START_TIMEOUT_S = 30.0  # spawning and importing pyrealsense2 on a loaded booth PC
PARTICIPANT_NAME = "booth host watcher"


@dataclass(frozen=True, slots=True)
class ServedBy:
    """One DDS camera's host as announced: ``host`` ("" when its device info names none), whether the
    watcher lists it now, and the wall-clock time (s since the epoch) it was last announced."""

    serial: str
    host: str
    online: bool
    announced_at_s: float


Snapshot = dict[str, ServedBy]


def _watch(connection: Connection, domain: int) -> None:
    """The watcher process: pyrealdds' device watcher on ``domain``; its view goes to ``connection`` on
    every change and every SEND_EVERY_S, until the parent closes the pipe."""
    from pyrealsense2 import pyrealdds as dds  # noqa: PLC0415 - only this process loads it

    lock = threading.Lock()
    changed = threading.Event()
    view: Snapshot = {}

    def added(_watcher: Any, device: Any) -> None:
        info = device.device_info()
        host = str(info.to_json().get(DEVICE_INFO_HOST_KEY, "") or "")
        with lock:
            view[info.serial] = ServedBy(info.serial, host, True, time.time())
        changed.set()

    def removed(_watcher: Any, device: Any) -> None:
        serial = device.device_info().serial
        with lock:
            if serial in view:
                last = view[serial]
                view[serial] = ServedBy(serial, last.host, False, last.announced_at_s)
        changed.set()

    participant = dds.participant()
    participant.init(domain, PARTICIPANT_NAME)
    watcher = dds.device_watcher(participant)
    watcher.on_device_added(added)
    watcher.on_device_removed(removed)
    watcher.start()
    connection.send(("ready", {}))
    try:
        while True:
            changed.wait(SEND_EVERY_S)
            changed.clear()
            with lock:
                snapshot = dict(view)
            connection.send(("view", snapshot))
            if connection.poll() and connection.recv() == "exit":
                return
    except (BrokenPipeError, EOFError, OSError):
        return  # the parent went away
    finally:
        watcher.stop()


class HostWatcher:
    """The hosts of the cameras on one DDS domain, kept fresh by a spawned watcher process (see the
    module docstring). ``target`` is the process's function (the default runs pyrealdds); a process that
    died is started again after ``restart_after_s``."""

    def __init__(self, domain: int, target: Callable[[Connection, int], None] = _watch,
                 restart_after_s: float = RESTART_AFTER_S) -> None:
        self.domain = check_domain(domain)
        self._target = target
        self._restart_after_s = restart_after_s
        self._spawn = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
        self._lock = threading.Lock()
        self._view: Snapshot = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._process: Any = None
        self._connection: Connection | None = None
        self.starts = 0

    def start(self) -> None:
        """Start watching (in the background; :meth:`snapshot` is empty until the first hosts are seen)."""
        if self._thread is not None:
            return
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dds-host-watcher", daemon=True)
        self._thread.start()

    def snapshot(self) -> Snapshot:
        """Every DDS camera seen so far, by serial, with its host."""
        with self._lock:
            return dict(self._view)

    def close(self) -> None:
        """Stop the watcher process; idempotent."""
        self._stop.set()
        connection, process = self._connection, self._process
        if connection is not None:
            with contextlib.suppress(OSError, ValueError):
                connection.send("exit")
        if process is not None:
            process.join(SEND_EVERY_S + 1.0)
            if process.is_alive():
                process.terminate()
                process.join(1.0)
        if connection is not None:
            connection.close()
        if self._thread is not None:
            self._thread.join(SEND_EVERY_S + 2.0)
            self._thread = None
        self._process = self._connection = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._serve_one_process()
            except Exception:  # the watcher must outlive any one process's failure
                log.exception("DDS host watcher: its process failed")
            if self._stop.wait(self._restart_after_s):
                return

    def _serve_one_process(self) -> None:
        parent, child = self._spawn.Pipe()
        process = self._spawn.Process(target=self._target, args=(child, self.domain), daemon=True,
                                      name="dds-host-watcher")
        process.start()
        child.close()
        self._process, self._connection = process, parent
        self.starts += 1
        try:
            if not parent.poll(START_TIMEOUT_S):
                log.warning("DDS host watcher: its process did not start within %.0f s", START_TIMEOUT_S)
                return
            while not self._stop.is_set():
                if not parent.poll(SEND_EVERY_S * 3):
                    log.warning("DDS host watcher: its process went silent; it is started again")
                    return
                kind, view = parent.recv()
                if kind == "view":
                    with self._lock:
                        self._view = {**{s: _offline(b) for s, b in self._view.items()}, **view}
        except (EOFError, OSError):
            if not self._stop.is_set():
                log.warning("DDS host watcher: its process ended (exit code %s); it is started again",
                            process.exitcode)
        finally:
            if process.is_alive() and not self._stop.is_set():
                process.terminate()
                process.join(1.0)


def _offline(served: ServedBy) -> ServedBy:
    """A camera the watcher's current process no longer lists: its last host, offline."""
    return ServedBy(served.serial, served.host, False, served.announced_at_s)
