"""A recording set's cameras as live frames: positions read on demand, one position looped at a steady rate.

Recordings are read with the project's reader (:func:`cameras.playback.read_recording`) in worker
processes that a crash costs only a retry (:class:`cameras.isolation.IsolatedPool`), one position at a
time when it is first asked for, and kept in memory for the next requests: the first position before
the host is ready, the next one in sorted order in the background while the current one is served
(operators and tests walk positions in order), and at most ``cached_positions`` at once, so a
standard booth of 24 positions at 848x480 does not need gigabytes per host.

Served timestamps are this host's clock at each tick (``system_time`` domain), so they increase like a
live camera's; each colour image keeps the offset it had from its depth image in the recording (at
most half a frame period). Frame numbers count served framesets per camera, from 1.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cameras.camera_host_server import TIMESTAMP_DOMAIN_SYSTEM_TIME, ServedCamera, ServedFrame
from cameras.errors import RecordingError
from cameras.isolation import IsolatedPool
from cameras.playback import read_recording
from cameras.recording import Recording
from cameras.recording_set import RecordingSet

CACHED_POSITIONS = 3  # the position served, the one prefetched and the one before (operators step back)
NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
MAX_CATCH_UP_TICKS = 1  # a host that fell behind skips ticks rather than sending a burst


@dataclass(frozen=True, slots=True, eq=False)
class PositionFrames:
    """One camera's frames at one position, as served: depth (H, W) uint16, colour (H, W, 3) uint8 or
    None, and each colour image's offset from its depth image (ns)."""

    depth: tuple[np.ndarray, ...]
    color: tuple[np.ndarray | None, ...]
    color_offset_ns: tuple[int, ...]

    @classmethod
    def of_recording(cls, recording: Recording, fps: int) -> PositionFrames:
        half_period_ns = NS_PER_S // (2 * fps)
        frames = recording.frames()
        offsets = tuple(
            int(np.clip(round((f.color_timestamp_ms - f.depth_timestamp_ms) * NS_PER_MS), -half_period_ns,
                        half_period_ns)) if f.color_rgb is not None else 0
            for f in frames
        )
        return cls(tuple(f.depth_raw for f in frames), tuple(f.color_rgb for f in frames), offsets)

    def __len__(self) -> int:
        return len(self.depth)


# What one position holds for each camera: its frames, or why it has none (no recording, unreadable,
# or recorded with another profile than the camera is served with)
Position = dict[str, PositionFrames | str]


def _mismatch(camera: ServedCamera, recording: Recording) -> str | None:
    """Why ``recording`` cannot be served as ``camera`` (whose streams are fixed once broadcast), or None."""
    depth, served = recording.depth_intrinsics, camera.depth_intrinsics
    if (depth.width, depth.height) != (served.width, served.height):
        return f"depth is {depth.width}x{depth.height} where the camera serves {served.width}x{served.height}"
    color, served = recording.color_intrinsics, camera.color_intrinsics
    if served is not None and color is not None and (color.width, color.height) != (served.width, served.height):
        return f"colour is {color.width}x{color.height} where the camera serves {served.width}x{served.height}"
    if not np.isclose(recording.depth_scale, camera.depth_scale, rtol=1e-6):
        return f"depth units are {recording.depth_scale} m where the camera serves {camera.depth_scale} m"
    return None


class PositionLibrary:
    """The positions of a recording set for some of its cameras, read on demand and cached.

    :meth:`describe` reads each camera's first recording to learn what to announce; :meth:`get` returns
    a position (reading it if needed), :meth:`prefetch` starts reading one in the background.
    """

    def __init__(self, recordings: RecordingSet, serials: Sequence[str], fps: int, pool: IsolatedPool,
                 cached_positions: int = CACHED_POSITIONS) -> None:
        self.recordings = recordings
        self.serials = tuple(serials)
        self.fps = fps
        self.names = tuple(recordings.positions)  # sorted by open_recording_set
        self._pool = pool
        self._pool_lock = threading.Lock()  # the pool serves one caller at a time
        self._cached = max(2, cached_positions)
        self._loads: OrderedDict[str, Future[Position]] = OrderedDict()
        self._loads_lock = threading.Lock()
        self._reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="position-reader")
        self.cameras: dict[str, ServedCamera] = {}

    def _read(self, paths: Sequence[Path]) -> list[Recording | BaseException]:
        with self._pool_lock:
            return self._pool.map(read_recording, [(path,) for path in paths])

    def describe(self) -> dict[str, ServedCamera]:
        """Each camera as its first recording (in position order) describes it; raises RecordingError
        naming the file when that recording cannot be read, or the camera when it recorded nothing."""
        first: dict[str, Path] = {}
        for files in self.recordings.positions.values():
            for serial in self.serials:
                if serial in files and serial not in first:
                    first[serial] = files[serial]
        silent = [serial for serial in self.serials if serial not in first]
        if silent:
            raise RecordingError(f"{self.recordings.root}: camera {silent[0]} has no recording in any position")
        paths = [first[serial] for serial in self.serials]
        for serial, result in zip(self.serials, self._read(paths), strict=True):
            if isinstance(result, BaseException):
                raise RecordingError(f"{first[serial]}: cannot be served: {result}") from result
            self.cameras[serial] = ServedCamera.of_recording(result, self.fps)
        return self.cameras

    def _load(self, name: str) -> Position:
        files = self.recordings.positions[name]
        present = [serial for serial in self.serials if serial in files]
        results = self._read([files[serial] for serial in present])
        position: Position = {serial: f"has no recording at {name}" for serial in self.serials}
        for serial, result in zip(present, results, strict=True):
            if isinstance(result, BaseException):
                position[serial] = f"{files[serial]} cannot be read: {result}"
                continue
            mismatch = _mismatch(self.cameras[serial], result)
            position[serial] = (f"{files[serial]}: {mismatch}" if mismatch
                                else PositionFrames.of_recording(result, self.fps))
        return position

    def _future(self, name: str) -> Future[Position]:
        if name not in self.recordings.positions:
            raise RecordingError(f"unknown position {name!r} (positions: {', '.join(self.names)})")
        with self._loads_lock:
            future = self._loads.get(name)
            if future is None:
                future = self._reader.submit(self._load, name)
                self._loads[name] = future
            self._loads.move_to_end(name)
            while len(self._loads) > self._cached:
                self._loads.popitem(last=False)
            return future

    def get(self, name: str) -> Position:
        """Position ``name`` (read now unless cached or being prefetched); RecordingError if unknown."""
        return self._future(name).result()

    def prefetch(self, name: str) -> None:
        """Start reading ``name`` in the background unless it is cached."""
        self._future(name)

    def next_after(self, name: str) -> str | None:
        index = self.names.index(name)
        return self.names[index + 1] if index + 1 < len(self.names) else None

    def close(self) -> None:
        self._reader.shutdown(wait=False, cancel_futures=True)


class PlaybackPublisher:
    """Publishes the current position's frames of every camera at ``fps`` on its own thread.

    ``publish(serial, frame)`` sends one frameset (see :class:`cameras.camera_host_server.DdsCameraServer`).
    :meth:`switch` hands over a new position; it is served from the next tick and :meth:`switch` returns
    once a tick of it has been published.
    """

    def __init__(self, serials: Sequence[str], fps: int, publish: Callable[[str, ServedFrame], object]) -> None:
        self._serials = tuple(serials)
        self._period_ns = NS_PER_S // fps
        self._publish = publish
        self._position: Mapping[str, PositionFrames | str] = {}
        self._pending: tuple[Mapping[str, PositionFrames | str], threading.Event] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._frame_numbers = dict.fromkeys(self._serials, 0)
        self._ticks = 0
        self._thread = threading.Thread(target=self._run, name="playback-publisher", daemon=True)
        self.error: BaseException | None = None

    def start(self, position: Mapping[str, PositionFrames | str]) -> None:
        self._position = position
        self._thread.start()

    def switch(self, position: Mapping[str, PositionFrames | str], timeout_s: float = 10.0) -> bool:
        """Serve ``position`` from the next tick; True once a tick of it was published."""
        served = threading.Event()
        with self._lock:
            if self._pending is not None:
                self._pending[1].set()  # superseded: its caller need not wait
            self._pending = (position, served)
        return served.wait(timeout_s) and self.error is None

    def _tick(self, now_ns: int) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._position = pending[0]
        for serial in self._serials:
            frames = self._position.get(serial)
            if not isinstance(frames, PositionFrames) or not len(frames):
                continue
            index = self._ticks % len(frames)
            number = self._frame_numbers[serial] = self._frame_numbers[serial] + 1
            color = frames.color[index]
            metadata = {"Frame Counter": number, "Frame Timestamp": now_ns // 1000}
            self._publish(serial, ServedFrame(
                depth=frames.depth[index], depth_timestamp_ns=now_ns, depth_frame_number=number,
                color=color, color_timestamp_ns=now_ns + frames.color_offset_ns[index], color_frame_number=number,
                timestamp_domain=TIMESTAMP_DOMAIN_SYSTEM_TIME, depth_metadata=metadata, color_metadata=metadata,
            ))
        self._ticks += 1
        if pending is not None:
            pending[1].set()

    def _run(self) -> None:
        next_tick = time.monotonic_ns()
        try:
            while not self._stop.is_set():
                self._tick(time.time_ns())
                next_tick += self._period_ns
                behind = time.monotonic_ns() - next_tick
                if behind > MAX_CATCH_UP_TICKS * self._period_ns:
                    next_tick += (behind // self._period_ns) * self._period_ns
                self._stop.wait(max(0, next_tick - time.monotonic_ns()) / NS_PER_S)
        except BaseException as error:  # reported by the host, which then exits: never a silent dead stream
            self.error = error
            with self._lock:
                if self._pending is not None:
                    self._pending[1].set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
