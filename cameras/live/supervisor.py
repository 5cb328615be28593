"""The API process's side of the camera process: start it, talk to it, and replace it when it dies.

librealsense can crash its process on an unplug, deadlock in ``pipeline.stop()`` and segfault
when pipelines start in parallel, so every SDK call runs in one spawned camera process
(:mod:`cameras.live.server`). The :class:`Supervisor` sends it requests over a pipe; several may
be in flight at once (a preview never waits for a capture), each answered under its own id, and
every silence is bounded by a timeout. A process that crashes or stays silent past a timeout is
killed; every request in flight fails with :class:`CameraProcessDownError`, and the next request
starts a fresh process. A receiver thread reads the pipe and hands each message to the request
that waits for it; the camera process's log records are logged here, under their own logger.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from cameras.errors import CameraError
from cameras.live.server import LOG, READY, START_NOTICE, serve
from cameras.live.timing import LiveTiming

log = logging.getLogger(__name__)

Target = Callable[[Connection, Callable[[], Any], "str | None"], None]
# The signals of a process that crashed by itself (librealsense segfaulting in a device's start).
# A SIGKILL or SIGTERM came from outside (the OOM killer, an operator, a watchdog): no fault of the
# camera being started, which is then not left out.
FAULT_SIGNALS = frozenset({signal.SIGSEGV, signal.SIGBUS, signal.SIGABRT, signal.SIGILL, signal.SIGFPE})
SHELL_SIGNAL_BASE = 128  # a process ended by signal N may also exit with 128 + N


def faulted(exitcode: int | None) -> bool:
    """True when a process's ``exitcode`` (multiprocessing's: -N for signal N) says it crashed by itself."""
    if exitcode is None:
        return False
    number = -exitcode if exitcode < 0 else exitcode - SHELL_SIGNAL_BASE
    return number in {int(s) for s in FAULT_SIGNALS}


class CameraProcessDownError(CameraError):
    """Raised by the Supervisor when the camera process crashed, hung past a timeout or did not start;
    the process has been stopped and is started afresh on the next request."""


@dataclass(slots=True)
class _Pending:
    generation: int
    replies: queue.SimpleQueue[tuple[Any, ...]]


class Supervisor:
    """Owns the camera process: starts it (spawn), multiplexes requests, times out every reply,
    kills it when it crashes or hangs, and starts a new one on the next request. ``context_json``
    is passed to the camera process's ``rs.context``."""

    def __init__(
        self,
        rs_loader: Callable[[], Any],
        timing: LiveTiming,
        target: Target = serve,
        context_json: str | None = None,
    ) -> None:
        self._rs_loader = rs_loader
        self._timing = timing
        self._target = target
        self._context_json = context_json
        self._spawn = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
        self._process: Any = None
        self._connection: Connection | None = None
        self._generation = 0
        self._start_lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._pending_lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._ids = itertools.count(1)
        self.starts = 0
        self.failures: list[str] = []
        self._starting = ""  # the camera whose pipeline the process is starting now
        self.crashed_starting: list[str] = []  # cameras that were starting when the process crashed, oldest first

    @property
    def pid(self) -> int | None:
        process = self._process
        return None if process is None else process.pid

    def alive(self) -> bool:
        process = self._process
        return process is not None and process.is_alive()

    def ensure_started(self) -> int:
        """Start the camera process if it is not running; returns how many times it was started."""
        with self._start_lock:
            if not self.alive():
                self._start()
            return self.starts

    def request(self, op: str, *args: Any, timeout_s: float) -> Any:
        """Send one request and return its value; raises its CameraError, or CameraProcessDownError."""
        for event in self.stream(op, *args, timeout_s=timeout_s):
            if event[0] == "done":
                return event[1]
        return None

    def stream(self, op: str, *args: Any, timeout_s: float) -> Iterator[tuple[Any, ...]]:
        """Send one request and yield its events, then ``("done", value)``. ``timeout_s`` bounds
        every silence of the process, not the whole request."""
        request_id, pending = self._send(op, args)
        try:
            while True:
                try:
                    kind, *payload = pending.replies.get(timeout=timeout_s)
                except queue.Empty:
                    reason = f"the camera process did not answer {op!r} within {timeout_s:g} s (hung)"
                    self._down(pending.generation, reason)
                    raise CameraProcessDownError(reason) from None
                if kind == "event":
                    yield tuple(payload)
                elif kind == "done":
                    yield ("done", payload[0])
                    return
                elif kind == "down":
                    raise CameraProcessDownError(payload[0])
                else:
                    raise payload[0]
        finally:
            with self._pending_lock:
                self._pending.pop(request_id, None)

    def check(self) -> bool:
        """The watchdog's probe: ping the process (started if needed) and replace it if it does not
        answer. Returns False when the process had to be (or could not be) restarted."""
        if self.starts == 0:
            return True  # nothing started yet, nothing to watch
        starts = self.starts
        try:
            self.request("ping", timeout_s=self._timing.message_timeout_s)
        except CameraProcessDownError:
            try:
                self.ensure_started()
            except CameraProcessDownError:
                return False
        return self.starts == starts

    def restart(self, reason: str) -> None:
        """Replace a running process now (e.g. one whose SDK calls have wedged)."""
        with self._start_lock:
            self._down(self._generation, reason)
            self._start()

    def close(self) -> None:
        """Ask the process to exit, kill it if it does not; idempotent."""
        with self._start_lock:
            process, connection = self._process, self._connection
            if process is None:
                return
            generation = self._generation
            if process.is_alive() and connection is not None:
                try:
                    with self._send_lock:
                        connection.send((0, "exit", ()))
                    process.join(self._timing.stop_timeout_s + self._timing.frame_timeout_s)
                except (OSError, ValueError):
                    pass  # the pipe is already gone
            self._down(generation, "the camera process was closed", record=False)

    # -- internals -------------------------------------------------------------------------------

    def _send(self, op: str, args: tuple[Any, ...]) -> tuple[int, _Pending]:
        with self._start_lock:
            if not self.alive():
                self._start()
            generation, connection = self._generation, self._connection
            request_id = next(self._ids)
            pending = _Pending(generation, queue.SimpleQueue())
            with self._pending_lock:
                self._pending[request_id] = pending
        assert connection is not None
        try:
            with self._send_lock:
                connection.send((request_id, op, args))
        except (OSError, ValueError) as error:
            self._down(generation, f"the camera process's pipe broke sending {op!r}: {error}")
        return request_id, pending

    def _start(self) -> None:
        if self._process is not None:
            self._kill(self._process, self._connection)
        parent, child = self._spawn.Pipe()
        process = self._spawn.Process(
            target=self._target, args=(child, self._rs_loader, self._context_json), daemon=True,
            name="realsense-camera-process",
        )
        process.start()
        child.close()
        self._generation += 1
        self._process, self._connection = process, parent
        self._starting = ""
        self.starts += 1
        first = self._first_message(parent, process)
        if first[0] != READY:
            reason = str(first[1]) if len(first) > 1 else f"unexpected first message {first[0]!r}"
            self._down(self._generation, reason)
            raise CameraProcessDownError(reason)
        threading.Thread(target=self._receive, args=(self._generation, parent, process),
                         name="camera-process-receiver", daemon=True).start()
        if self.starts > 1:
            log.warning("camera process started again (start %d, pid %s)", self.starts, process.pid)

    def _first_message(self, connection: Connection, process: Any) -> tuple[Any, ...]:
        deadline = time.monotonic() + self._timing.process_start_timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not connection.poll(remaining):
                return ("failed", f"the camera process did not start within "
                                  f"{self._timing.process_start_timeout_s:g} s")
            try:
                _, kind, *payload = connection.recv()
            except (EOFError, OSError):
                process.join(self._timing.kill_grace_s)
                return ("failed", f"the camera process died while starting (exit code {process.exitcode})")
            if kind == LOG:
                relay_record(*payload)
                continue
            return (kind, *payload)

    def _receive(self, generation: int, connection: Connection, process: Any) -> None:
        while True:
            try:
                request_id, kind, *payload = connection.recv()
            except (EOFError, OSError, TypeError) as error:
                if connection.closed:  # closed here (_down, close) while it waited: the read fails, TypeError included
                    return
                if isinstance(error, TypeError):
                    raise
                if generation == self._generation:
                    process.join(self._timing.kill_grace_s)
                    starting, self._starting = self._starting, ""
                    where = f" while starting camera {starting}" if starting else ""
                    if starting and faulted(process.exitcode):
                        self.crashed_starting.append(starting)
                    self._down(generation, f"the camera process crashed{where} (exit code {process.exitcode})")
                return
            if kind == LOG:
                relay_record(*payload)
                continue
            if kind == START_NOTICE:
                self._starting = payload[0]
                continue
            with self._pending_lock:
                pending = self._pending.get(request_id)
            if pending is not None and pending.generation == generation:
                pending.replies.put((kind, *payload))

    def _down(self, generation: int, reason: str, record: bool = True) -> None:
        """Kill the process of ``generation`` (if it is still the current one) and fail its requests."""
        with self._start_lock:
            if generation != self._generation or self._process is None:
                return
            process, connection = self._process, self._connection
            self._process, self._connection = None, None
            self._generation += 1
            if record:
                self.failures.append(reason)
                log.error("camera process: %s", reason)
        with self._pending_lock:
            failed = [pending for pending in self._pending.values() if pending.generation == generation]
        for pending in failed:
            pending.replies.put(("down", reason))
        self._kill(process, connection)

    def _kill(self, process: Any, connection: Connection | None) -> None:
        if connection is not None:
            connection.close()
        if process is not None and process.is_alive():
            process.terminate()
            process.join(self._timing.kill_grace_s)
            if process.is_alive():
                process.kill()
                process.join(self._timing.kill_grace_s)


def relay_record(level: int, name: str, message: str, serial: str | None = None) -> None:
    """Log a camera-process record in this process, with the camera it is about as ``serial``."""
    logging.getLogger(name).log(level, message, extra={} if serial is None else {"serial": serial})


class Watchdog:
    """Probes the camera process every ``interval_s`` from a daemon thread (see Supervisor.check)."""

    def __init__(self, supervisor: Supervisor, interval_s: float, on_restart: Callable[[], None] | None = None):
        self._supervisor = supervisor
        self._interval_s = interval_s
        self._on_restart = on_restart
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            if not self._supervisor.check() and self._on_restart is not None:
                self._on_restart()
