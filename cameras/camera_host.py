"""``booth camera-host``: serve RealSense cameras over DDS, from a recording set or from this host's devices.

Both modes speak one line protocol on standard output, so a supervisor (or a test) can follow them:

- ``ready`` once every served camera is broadcast (librealsense clients list them about 3 s later);
- ``serving <position>`` (playback) once the publishing loop serves that position: every frame published
  after the line is of that position. It follows ``ready``'s first position and each position named on a
  line of standard input (e.g. ``h02-c1``; blank lines are ignored, end of input changes nothing);
- ``error <message>`` when a line of input names no position of the set (the host serves on).

Diagnostics go to standard error, each line naming the camera or file. SIGTERM or SIGINT disconnect every
camera with a DDS disconnect broadcast (clients drop them at once) and end the process with status 0.

A camera with no recording at a position (or whose recording there cannot be read, or was made with
another resolution) publishes no frames while that position is served, and standard error says so: a
client then sees a connected camera whose frames time out, never another position's frames.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from cameras.booth_config import HOST_NAME, load_booth_config
from cameras.camera_host_devices import DeviceHost
from cameras.camera_host_playback import PlaybackPublisher, Position, PositionFrames, PositionLibrary
from cameras.camera_host_server import DdsCameraServer, ServedFrame, pyrealdds
from cameras.dds import DEVICE_INFO_TOPIC, DdsError, check_domain, serving_host_name
from cameras.errors import CameraError, RecordingError
from cameras.interface import StreamProfile, capture_settings
from cameras.isolation import IsolatedPool
from cameras.recording_set import open_recording_set

DEFAULT_DOMAIN = 0  # librealsense's own default DDS domain
MIN_FPS = 1
MAX_FPS = 300  # the fastest D4xx depth mode
# 12 devices broadcast at once from one process were discovered as 11; spaced broadcasts all were
BROADCAST_SPACING_S = 0.25
# pyrealdds sends every device-info of a host when its broadcast writer matches a new client, and each device's
# own writer may not have matched that client yet: its volatile message is then lost and the client never lists
# the camera (1 camera in about 8 service starts on 4 loopback hosts, missing for minutes). Re-sending every
# device-info this often bounds that to a few seconds; a client that knows a device ignores its repeat.
REBROADCAST_PERIOD_S = 3.0
# reader processes: each costs a Python with librealsense (2-4 s of CPU to start); one reads a position of
# a few cameras in about a second, two pay off from a PC's worth of cameras up (several hosts start at once)
READ_WORKERS_MAX = 2
CAMERAS_PER_READER = 4
SWITCH_TIMEOUT_S = 30.0  # reading a position takes about a second; a publisher stuck this long has failed


def check_fps(fps: object) -> int:
    """``fps`` as an int in [1, 300]; DdsError naming the value otherwise (DDS profiles carry integer rates)."""
    if isinstance(fps, bool) or not isinstance(fps, int) or not MIN_FPS <= fps <= MAX_FPS:
        raise DdsError(f"--fps: {fps!r} is not an integer frame rate in [{MIN_FPS}, {MAX_FPS}]")
    return fps


def check_host_name(name: str | None) -> str | None:
    """``--name`` as given (None: this machine's name); DdsError naming it when it is no host name."""
    if name is not None and not HOST_NAME.match(name):
        raise DdsError(f"--name: {name!r} is not a host name (letters, digits, '.', '-', '_'; at most 63 characters)")
    return name


class HostOutput:
    """The host's line protocol on standard output and its diagnostics on standard error."""

    def __init__(self, out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> None:
        self._out = out
        self._err = err
        self._lock = threading.Lock()

    def say(self, line: str) -> None:
        with self._lock:
            print(line, file=self._out, flush=True)

    def warn(self, message: str) -> None:
        with self._lock:
            print(f"camera-host: {message}", file=self._err, flush=True)


class Participant:
    """This process's pyrealdds participant on one domain."""

    def __init__(self, domain: int, role: str, host_name: str | None = None) -> None:
        dds = pyrealdds()
        self.domain = check_domain(domain, "--domain")
        self.handle = dds.participant()
        try:
            self.handle.init(self.domain, f"booth camera-host {role} @{host_name or serving_host_name()}")
        except RuntimeError as error:
            raise DdsError(f"DDS domain {self.domain}: cannot join: {error}") from error
        self._device_info = dds.message.flexible.create_topic(self.handle, DEVICE_INFO_TOPIC)

    def rebroadcast(self) -> None:
        """Send every device-info broadcast on this participant again (see ``REBROADCAST_PERIOD_S``).

        pyrealdds offers no call for it; its broadcaster re-sends when a reader of the device-info topic
        joins, so a reader of this participant's own joins and leaves."""
        reader = pyrealdds().topic_reader(self._device_info)
        reader.run(pyrealdds().topic_reader.qos())
        reader.stop()


class Rebroadcaster:
    """Calls :meth:`Participant.rebroadcast` every ``REBROADCAST_PERIOD_S`` from :meth:`due` checks."""

    def __init__(self, participant: Participant, output: HostOutput, period_s: float = REBROADCAST_PERIOD_S) -> None:
        self._participant = participant
        self._output = output
        self._period_s = period_s
        self._last = time.monotonic()

    def due(self) -> None:
        """Rebroadcast if the period has passed since the last one; a failure is reported, never raised."""
        if time.monotonic() - self._last < self._period_s:
            return
        self._last = time.monotonic()
        try:
            self._participant.rebroadcast()
        except RuntimeError as error:
            self._output.warn(f"re-sending the cameras' device-info failed: {error}")


def broadcast_all(servers: Iterable[DdsCameraServer]) -> None:
    """Broadcast each server, spaced (see ``BROADCAST_SPACING_S``)."""
    for index, server in enumerate(servers):
        if index:
            threading.Event().wait(BROADCAST_SPACING_S)
        server.broadcast()


def disconnect_all(servers: Iterable[DdsCameraServer], output: HostOutput) -> None:
    """Broadcast every server's disconnect; a failure is reported and the others still go."""
    for server in servers:
        try:
            server.disconnect()
        except RuntimeError as error:
            output.warn(f"camera {server.serial}: disconnect failed: {error}")


@dataclass
class StopSignal:
    """Set by SIGTERM or SIGINT; the previous handlers are restored by :meth:`restore`."""

    event: threading.Event
    previous: dict[int, Any]

    @classmethod
    def install(cls) -> StopSignal:
        event = threading.Event()

        def handler(_signum: int, _frame: FrameType | None) -> None:
            event.set()

        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
        return cls(event, previous)

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


def _read_commands(commands: TextIO, handle: Callable[[str], None], stop: threading.Event) -> None:
    for line in commands:
        if stop.is_set():
            return
        if line.strip():
            handle(line.strip())


class PlaybackHost:
    """Serves the cameras of a recording set over DDS, one position at a time (see the module docstring)."""

    def __init__(self, root: Path, serials: Sequence[str] | None, domain: int, fps: int | None,
                 output: HostOutput, pool: IsolatedPool, host_name: str | None = None) -> None:
        self.recordings = open_recording_set(Path(root))
        booth = self.recordings.booth
        chosen = list(dict.fromkeys(serials)) if serials else list(booth.serials)
        unknown = [serial for serial in chosen if serial not in booth.serials]
        if unknown:
            raise RecordingError(f"{self.recordings.root}: camera {unknown[0]} is not in booth.toml "
                                 f"(cameras: {', '.join(booth.serials)})")
        self.fps = check_fps(fps if fps is not None else capture_settings(booth).profile.fps)
        self.domain = check_domain(domain, "--domain")
        self.output = output
        self.host_name = host_name
        self.library = PositionLibrary(self.recordings, chosen, self.fps, pool)
        self.servers: dict[str, DdsCameraServer] = {}
        self.participant: Participant | None = None
        self.publisher: PlaybackPublisher | None = None
        self._switch_lock = threading.Lock()

    def _publish(self, serial: str, frame: ServedFrame) -> None:
        self.servers[serial].publish(frame)

    def _report(self, name: str, position: Position) -> None:
        for serial, frames in position.items():
            if not isinstance(frames, PositionFrames):
                self.output.warn(f"camera {serial} sends no frames at {name}: {frames}")

    def start(self) -> None:
        """Read the first position, describe and broadcast the cameras, and start publishing."""
        cameras = self.library.describe()
        first = self.library.names[0]
        position = self.library.get(first)
        participant = Participant(self.domain, "playback", self.host_name)
        self.participant = participant  # the servers live on it
        self.servers = {serial: DdsCameraServer(participant.handle, camera, self.host_name)
                        for serial, camera in cameras.items()}
        self._warn_slow_images()
        self.publisher = PlaybackPublisher(list(self.servers), self.fps, self._publish)
        self.publisher.start(position)
        self._report(first, position)
        self.output.say(f"serving {first}")
        self._prefetch_after(first)
        broadcast_all(self.servers.values())
        self.output.say("ready")

    def _warn_slow_images(self) -> None:
        slow = [serial for serial, server in self.servers.items() if not server.fast_images]
        if slow:
            self.output.warn(f"pyrealdds does not expose its image buffers: images are converted the slow way "
                             f"(10-30 ms per 848x480 image) for cameras {', '.join(slow)}")

    def _prefetch_after(self, name: str) -> None:
        following = self.library.next_after(name)
        if following is not None:
            self.library.prefetch(following)

    def switch(self, name: str) -> None:
        """Serve position ``name``; says ``serving <name>`` once it is served or ``error ...`` if unknown."""
        assert self.publisher is not None
        with self._switch_lock:
            try:
                position = self.library.get(name)
            except RecordingError as error:
                self.output.say(f"error {error}")
                return
            self._report(name, position)
            if not self.publisher.switch(position, SWITCH_TIMEOUT_S):
                raise CameraError(f"the publishing loop stopped: {self.publisher.error!r}")
            self.output.say(f"serving {name}")
            self._prefetch_after(name)

    def stop(self) -> None:
        if self.publisher is not None:
            self.publisher.stop()
        disconnect_all(self.servers.values(), self.output)
        self.library.close()


def run_playback_host(root: Path, serials: Sequence[str] | None = None, domain: int = DEFAULT_DOMAIN,
                      fps: int | None = None, commands: TextIO = sys.stdin, output: HostOutput | None = None,
                      host_name: str | None = None) -> int:
    """Run ``booth camera-host --playback ROOT`` until SIGTERM or SIGINT (see the module docstring).

    Bad input (no such folder, no positions, an unknown serial, a first recording that cannot be read, a
    bad domain or rate) raises a CameraError naming it before anything is broadcast.
    """
    output = output or HostOutput()
    stop = StopSignal.install()
    cameras = len(serials) if serials else CAMERAS_PER_READER * READ_WORKERS_MAX
    pool = IsolatedPool(min(READ_WORKERS_MAX, -(-cameras // CAMERAS_PER_READER)))
    host = None
    try:
        host = PlaybackHost(root, serials, domain, fps, output, pool, check_host_name(host_name))
        host.start()
        failure: list[BaseException] = []

        def handle(line: str) -> None:
            try:
                host.switch(line)
            except Exception as error:  # the host must not serve on with a dead command reader
                failure.append(error)
                stop.event.set()

        reader = threading.Thread(target=_read_commands, args=(commands, handle, stop.event),
                                  name="camera-host-commands", daemon=True)
        reader.start()
        assert host.participant is not None
        rebroadcaster = Rebroadcaster(host.participant, output)
        while not stop.event.wait(0.5):
            if host.publisher is not None and host.publisher.error is not None:
                raise CameraError(f"the publishing loop stopped: {host.publisher.error!r}")
            rebroadcaster.due()
        if failure:
            raise failure[0]
        return 0
    finally:
        if host is not None:
            host.stop()
        pool.shutdown(wait=False)
        stop.restore()


def device_profile(booth: Path | None, fps: int | None) -> StreamProfile:
    """The profile a device host streams: ``booth``'s ``[capture]`` (or the defaults), at ``fps`` if given."""
    profile = capture_settings(load_booth_config(booth)).profile if booth is not None else StreamProfile()
    return dataclasses.replace(profile, fps=check_fps(fps)) if fps is not None else profile


def run_device_host(serials: Sequence[str] | None = None, domain: int = DEFAULT_DOMAIN, booth: Path | None = None,
                    fps: int | None = None, source_domain: int | None = None,
                    output: HostOutput | None = None, host_name: str | None = None) -> int:
    """Run ``booth camera-host --devices`` until SIGTERM or SIGINT: this host's USB cameras (or, with
    ``source_domain``, the cameras DDS domain ``source_domain`` lists) served on ``domain`` at the profile of
    ``booth`` (a booth.toml; default 848x480 at 30 fps). Cameras that leave are disconnected and cameras
    that (re)appear are served, while the host runs. Raises a CameraError naming the domain, file or
    cameras when nothing can be served."""
    output = output or HostOutput()
    profile = device_profile(booth, fps)
    domain = check_domain(domain, "--domain")
    host_name = check_host_name(host_name)
    if source_domain is not None and check_domain(source_domain, "--source-dds-domain") == domain:
        raise DdsError(f"--source-dds-domain {source_domain} is the domain served: a relay would serve itself")
    stop = StopSignal.install()
    host = None
    try:
        participant = Participant(domain, "devices", host_name)
        host = DeviceHost(serials, participant.handle, profile, source_domain, output.warn, host_name)
        servers = host.open_all(host.wait_for_cameras())
        broadcast_all(servers)
        output.say("ready")
        supervisor = threading.Thread(target=host.supervise, args=(stop.event,), name="camera-host-supervisor",
                                      daemon=True)
        supervisor.start()
        # No periodic re-send here: this host's cameras come and go (unplugged, a relay's upstream gone),
        # and pyrealdds' broadcaster re-announced a camera it had just disconnected (relay test).
        while not stop.event.wait(0.5):
            pass
        supervisor.join(timeout=5)
        return 0
    finally:
        if host is not None:
            host.close()
        stop.restore()
