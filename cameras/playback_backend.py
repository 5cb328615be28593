"""The playback backend: a recording set (DESIGN.md section 3) acts as the booth.

"Capture at height N" serves the next unused capture of height N (``h<NN>-c<K>``, K ascending)
for every camera that recorded it; a booth camera without a recording of it is reported as not
connected. Files are ``.bag`` or ``.db3``, read with ``cameras.playback`` (non-real-time, lossless)
in spawned worker processes that persist while the backend is open: a librealsense crash costs a
retry of the files in flight, never the caller. A burst serves the first K frames of a recording
(all of them when it holds fewer). Fault injection (:class:`cameras.interface.Fault`) makes
cameras vanish mid-burst, time out or be missing; corrupt or truncated files fail as they are.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from cameras.errors import CameraDeviceError, CameraError, CameraUnavailableError, RecordingError
from cameras.interface import Fault, SimulatedBooth, StreamProfile
from cameras.isolation import IsolatedPool
from cameras.playback import device_info, load_playback_device, read_recording, rs_module
from cameras.recording import DeviceInfo, Recording
from cameras.recording_set import open_recording_set

POSITION_NAME = re.compile(r"h(?P<height>\d+)-c(?P<capture>\d+)")


def _read(path: Path) -> Recording:
    return read_recording(path)


def _device_of(path: Path) -> DeviceInfo:
    rs = rs_module()
    device, _ = load_playback_device(rs, path)
    return device_info(rs, device)


def captures_by_height(position_names: Sequence[str]) -> dict[int, tuple[str, ...]]:
    """``h<NN>-c<K>`` names grouped by height index, captures in ascending K; other names are skipped."""
    found: dict[int, list[tuple[int, str]]] = {}
    for name in position_names:
        match = POSITION_NAME.fullmatch(name)
        if match:
            found.setdefault(int(match["height"]), []).append((int(match["capture"]), name))
    return {height: tuple(name for _, name in sorted(names)) for height, names in found.items()}


class PlaybackBackend(SimulatedBooth):
    """A recording set at ``root`` as a camera backend, read by ``workers`` spawned processes, or by
    ``pool`` when given (shared between backends; then closing the backend leaves it running)."""

    name = "playback"

    def __init__(
        self,
        root: Path,
        faults: Sequence[Fault] = (),
        workers: int = 2,
        clock: Callable[[], float] = time.time,
        pool: IsolatedPool | None = None,
    ) -> None:
        self._set = open_recording_set(Path(root))
        super().__init__(self._set.booth, faults, clock)
        self._by_height = captures_by_height(list(self._set.positions))
        self._owns_pool = pool is None
        self._pool = pool or IsolatedPool(workers)
        self._infos: dict[str, DeviceInfo] | None = None

    @property
    def root(self) -> Path:
        return self._set.root

    def _devices(self) -> dict[str, DeviceInfo]:
        if self._infos is None:
            self._infos = self._read_device_infos()
        return self._infos

    def _read_device_infos(self) -> dict[str, DeviceInfo]:
        first: dict[str, Path] = {}
        for files in self._set.positions.values():
            for serial, path in files.items():
                first.setdefault(serial, path)
        serials = [serial for serial in self._set.booth.serials if serial in first]
        unread = {"name": "unknown", "firmware": "", "product_id": "", "usb_type": ""}
        infos = {serial: DeviceInfo(serial, **unread) for serial in serials}
        for index, result in self._pool.run(_device_of, [(first[serial],) for serial in serials]):
            if isinstance(result, DeviceInfo) and result.serial == serials[index]:
                infos[serials[index]] = result  # an unreadable file keeps the placeholder: its burst will say why
        return infos

    def open(self, profile: StreamProfile | None = None) -> None:
        super().open(profile)
        self._devices()  # starts the workers and reads each camera's device info once, before the first burst

    def _captures_of(self, height: int) -> tuple[str, ...]:
        return self._by_height.get(height, ())

    def _produce(
        self, source: str, serials: Sequence[str], frames: int, burst: int
    ) -> Iterator[tuple[str, Recording | CameraDeviceError]]:
        files = self._set.positions[source]
        readable = [serial for serial in serials if serial in files]
        for serial in serials:
            if serial not in files:
                yield serial, CameraUnavailableError(serial, f"{self.root.name}/{source} holds no recording of it")
        for index, result in self._pool.run(_read, [(files[serial],) for serial in readable]):
            serial = readable[index]
            yield serial, self._checked(serial, files[serial], result)

    def _checked(self, serial: str, path: Path, result: object) -> Recording | CameraDeviceError:
        if isinstance(result, Recording):
            if result.serial == serial:
                return result
            return CameraDeviceError(serial, f"{path}: recorded by camera {result.serial}, not {serial}")
        cause = result if isinstance(result, BaseException) else CameraError(repr(result))
        error = CameraDeviceError(serial, str(cause) if isinstance(cause, RecordingError) else f"{path}: {cause}")
        error.__cause__ = cause
        return error

    def _release(self) -> None:
        if self._owns_pool:
            self._pool.shutdown()
