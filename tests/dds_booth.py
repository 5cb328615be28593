"""Booths of ``booth camera-host`` processes for tests: a free DDS domain, hosts started and steered.

Import it from tests (it is a plain module, not a conftest)::

    from tests.dds_booth import camera_hosts, free_domain

    domain = free_domain()
    with camera_hosts(recording_set, [serials[:3], serials[3:6]], domain, fps=15) as hosts:
        context = open_dds_context(domain)          # cameras.dds
        wait_for_devices(context, serials[:6])      # about 3 s of discovery
        hosts.switch("h02-c1")                      # every host serves h02-c1 from now on
        hosts.kill(1)                               # SIGKILL: its cameras vanish ~3 s later
        hosts.restart(1)                            # back, serving h02-c1 again

Other agents run DDS processes on the same machine: :func:`free_domain` picks a domain no participant
of this machine uses and no other test process holds, and keeps it held for this process's life.
Hosts are ended (SIGCONT, SIGTERM, then SIGKILL) when the ``with`` block ends, however it ends.
"""

from __future__ import annotations

import fcntl
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO

TEST_DOMAINS = range(100, 232)  # 0-99 are left to people; 232 is the last domain RTPS ports allow
READY_TIMEOUT_S = 90.0  # spawning readers and reading the first position takes 2-10 s on a loaded 2-core host
SWITCH_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
_LOCK_DIR = Path(tempfile.gettempdir()) / "booth-dds-domains"
_held_domains: dict[int, int] = {}  # domain -> lock file descriptor, held until this process ends
_held_lock = threading.Lock()


def _udp_port_free(port: int) -> bool:
    # FastDDS binds its discovery ports with SO_REUSEADDR; a bind without it fails while any participant
    # of this machine holds the port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def domain_in_use(domain: int) -> bool:
    """Whether a DDS participant of this machine is on ``domain`` (its RTPS discovery ports are bound)."""
    multicast = 7400 + 250 * domain
    first_unicast = multicast + 10  # participant 0's; later participants take +2, +4, ...
    return not (_udp_port_free(multicast) and _udp_port_free(first_unicast))


def free_domain() -> int:
    """A DDS domain in 100-231 that no participant of this machine uses and no other test process holds.

    The search starts at a point drawn from the process id and a random number; the domain found stays
    held (a lock file) until this process ends, so parallel test runs never get the same one.
    """
    _LOCK_DIR.mkdir(exist_ok=True)
    domains = list(TEST_DOMAINS)
    start = (os.getpid() + random.randrange(len(domains))) % len(domains)
    for domain in domains[start:] + domains[:start]:
        with _held_lock:
            if domain in _held_domains:
                continue
            descriptor = os.open(_LOCK_DIR / f"{domain}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(descriptor)
                continue
            if domain_in_use(domain):
                fcntl.flock(descriptor, fcntl.LOCK_UN)
                os.close(descriptor)
                continue
            _held_domains[domain] = descriptor
            return domain
    raise RuntimeError(f"no free DDS domain in {TEST_DOMAINS.start}-{TEST_DOMAINS.stop - 1} on this machine")


class HostError(RuntimeError):
    """A camera host did not start, refused a command, or did not answer in time (its stderr attached)."""


class HostProcess:
    """One ``booth camera-host`` process: its command, its output lines and its standard error."""

    def __init__(self, arguments: Sequence[str], name: str, niceness: int = 0) -> None:
        self.arguments = list(arguments)
        self.name = name
        self.niceness = niceness
        self.process: subprocess.Popen[str] | None = None
        self.stopped = False  # SIGSTOP-ed by the test
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr: IO[str] | None = None

    def start(self, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        """Start the process and wait for its ``ready`` line; a process the SDK crashed (ended by a
        signal: a segfault before "ready" was seen in a run of the suite) is started once
        more, as systemd's ``Restart=always`` does for the booth's camera hosts."""
        try:
            self._start(ready_timeout_s)
        except HostError:
            code = self.process.poll() if self.process else None
            if code is None or code >= 0:
                raise
            self.end()
            self._start(ready_timeout_s)

    def _start(self, ready_timeout_s: float) -> None:
        self.stopped = False
        self._lines = queue.Queue()
        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8")  # noqa: SIM115 - lives as long as the host
        self.process = subprocess.Popen(
            [*(["nice", "-n", str(self.niceness)] if self.niceness else []),  # nice execs: the pid is the host's
             sys.executable, "-m", "service.cli", "camera-host", *self.arguments],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1,
        )
        threading.Thread(target=self._pump, args=(self.process.stdout, self._lines), daemon=True,
                         name=f"{self.name}-stdout").start()
        self.expect("ready", ready_timeout_s)

    @staticmethod
    def _pump(stream: IO[str] | None, lines: queue.Queue[str | None]) -> None:
        assert stream is not None
        for line in stream:
            lines.put(line.rstrip("\n"))
        lines.put(None)  # end of output: the process is gone

    def stderr(self) -> str:
        """What the process wrote to standard error so far."""
        if self._stderr is None:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        text = self._stderr.read()
        self._stderr.seek(0, os.SEEK_END)
        return text

    def fail(self, message: str) -> HostError:
        code = self.process.poll() if self.process else None
        status = f"exit status {code}" if code is not None else "still running"
        return HostError(f"{self.name} ({status}): {message}\n--- its stderr ---\n{self.stderr()[-4000:]}")

    def expect(self, wanted: str, timeout_s: float) -> None:
        """Read output lines until ``wanted``; HostError on an ``error`` line, an exit or a timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise self.fail(f"no {wanted!r} within {timeout_s:.0f} s") from None
            if line is None:
                raise self.fail(f"ended before {wanted!r}")
            if line == wanted:
                return
            if line.startswith("error"):
                raise self.fail(line)

    def send(self, line: str) -> None:
        assert self.process is not None and self.process.stdin is not None
        try:
            self.process.stdin.write(line + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError) as error:
            raise self.fail(f"cannot send {line!r}: {error}") from error

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            assert self.process is not None
            self.process.send_signal(sig)

    def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """Wait for the process to end; its exit status, or None if it is still running."""
        if self.process is None:
            return None
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def end(self) -> None:
        """SIGCONT (a stopped process cannot act on SIGTERM), SIGTERM, and SIGKILL if it lingers."""
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGCONT)
            self.stopped = False
            self.process.send_signal(signal.SIGTERM)
            if self.wait() is None:
                self.process.kill()
                self.process.wait()
        for stream in (self.process.stdin, self.process.stdout):
            if stream is not None:
                with suppress(OSError):
                    stream.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None


class CameraHosts:
    """Camera hosts serving groups of one recording set's cameras on one domain (see :func:`camera_hosts`)."""

    def __init__(self, recording_set: Path, groups: Sequence[Sequence[str]], domain: int, fps: float,
                 names: Sequence[str] | None = None, niceness: int = 0) -> None:
        if not float(fps).is_integer():
            raise ValueError(f"fps {fps}: a camera host serves whole frame rates (DDS profiles carry integers)")
        self.recording_set = Path(recording_set)
        self.groups = [list(group) for group in groups]
        self.domain = domain
        self.fps = int(fps)
        if names is not None and len(names) != len(self.groups):
            raise ValueError(f"{len(names)} host names for {len(self.groups)} hosts")
        self.names = list(names) if names is not None else None
        self.hosts = [
            HostProcess(["--playback", str(self.recording_set), "--serials", ",".join(group), "--domain",
                         str(domain), "--fps", str(self.fps), *(["--name", self.names[index]] if self.names else [])],
                        f"camera-host {index} ({','.join(group)})", niceness)
            for index, group in enumerate(self.groups)
        ]
        self.position: str | None = None  # the position switched to last; None: each host's first

    def start(self, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        """Start every host (all at once) and wait until each says ``ready``."""
        errors: list[HostError] = []

        def start(host: HostProcess) -> None:
            try:
                host.start(ready_timeout_s)
            except HostError as error:
                errors.append(error)

        threads = [threading.Thread(target=start, args=(host,)) for host in self.hosts]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        if errors:
            raise errors[0]

    def switch(self, position: str, timeout_s: float = SWITCH_TIMEOUT_S) -> None:
        """Every running host serves ``position`` when this returns (each said ``serving <position>``).

        A stopped (SIGSTOP) or dead host is skipped; :meth:`restart` brings a host to this position."""
        self.position = position
        live = [host for host in self.hosts if host.alive and not host.stopped]
        for host in live:
            host.send(position)
        for host in live:
            host.expect(f"serving {position}", timeout_s)

    def kill(self, index: int, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` (default SIGKILL) to host ``index`` and, unless it is SIGSTOP/SIGCONT, wait for its end."""
        host = self.hosts[index]
        host.signal(sig)
        if sig in (signal.SIGSTOP, signal.SIGCONT):
            host.stopped = sig == signal.SIGSTOP
        elif host.wait() is None:
            raise host.fail(f"did not end on signal {signal.Signals(sig).name}")

    def stop(self, index: int) -> None:
        """SIGSTOP host ``index``: it stays on the network but sends nothing, like a hung PC."""
        host = self.hosts[index]
        host.signal(signal.SIGSTOP)
        host.stopped = True

    def cont(self, index: int) -> None:
        """SIGCONT host ``index`` after :meth:`stop`."""
        host = self.hosts[index]
        host.signal(signal.SIGCONT)
        host.stopped = False

    def restart(self, index: int, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        """End host ``index`` if it runs (SIGKILL), start it again, and bring it to :attr:`position`."""
        host = self.hosts[index]
        host.signal(signal.SIGKILL)
        host.wait()
        host.end()
        host.start(ready_timeout_s)
        if self.position is not None:
            host.send(self.position)
            host.expect(f"serving {self.position}", SWITCH_TIMEOUT_S)

    def close(self) -> None:
        """End every host (see :meth:`HostProcess.end`); never leaves a process behind."""
        for host in self.hosts:
            host.end()


@contextmanager
def camera_hosts(recording_set: Path, groups: Sequence[Sequence[str]], domain: int, fps: float = 15,
                 ready_timeout_s: float = READY_TIMEOUT_S, names: Sequence[str] | None = None,
                 niceness: int = 0) -> Iterator[CameraHosts]:
    """One ``booth camera-host --playback`` process per group of serials, all on ``domain`` at ``fps`` (a whole
    number of frames per second), each announcing the host name of ``names`` (default: this machine's) and
    run at ``niceness`` (hosts that stand for other PCs leave this one's cores to the service first);
    yields once every host said ``ready`` (a HostError with the host's stderr if one did not)."""
    hosts = CameraHosts(recording_set, groups, domain, fps, names, niceness)
    try:
        hosts.start(ready_timeout_s)
        yield hosts
    finally:
        hosts.close()
