"""A fake of the part of ``pyrealsense2`` the live backend uses, for the failure shapes a real SDK
served over DDS cannot produce: a device that raises while being listed, framesets without a
stream, a USB 2 link, a camera busy in another process, power-state failures, a stalled or
unplugged camera, a wait that ignores its timeout, a deadlocked ``stop()``, a crash in ``start()``.

It behaves as librealsense documents: pipelines stream at their profile's rate from ``start``
until ``stop`` (a reader that falls behind gets the newest frameset, with a frame-number gap);
``try_wait_for_frames`` returns ``(False, frameset)`` after its timeout; a frameset lacking a
stream returns a null frame that is falsy and whose ``get_data`` raises (librealsense #2280);
``query_devices`` returns a list whose items are created on access (where creating one can
raise, e.g. "failed to set power state"); a device is listed with the sensors it has. It has no
raising ``wait_for_frames``: calling it would fail the test.

``fake_rs(FakeBooth(...))`` builds the module; ``functools.partial(fake_rs, spec)`` pickles into
the spawned camera process. ``FakeBooth.usb_state`` names a JSON file the fake reads while it
runs, so a test can unplug, replug or break a camera in the running camera process::

    {"unplugged": [serial, ...], "incomplete": [...], "listing_error": [...], "info_error": [...],
     "busy": [...], "stalled": [...]}

(``listing_error``: reading the serial raises, so the device cannot even be named; ``info_error``:
the serial reads but the firmware version raises; ``busy``: another process holds it.)
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from cameras.interface import Fault, FaultKind

FAKE_SIZE = (424, 240)  # width, height of both fake streams
FAKE_DEPTH_SCALE = 0.001
FAKE_TEMPERATURE_C = 41.5
BOOTH_SERIALS = ("213622070101", "213622070102", "213622070103", "213622070104")
COLOR_FROM_DEPTH = np.array(
    [[1.0, 0.0, 0.0, 0.015], [0.0, 1.0, 0.0, 0.0002], [0.0, 0.0, 1.0, -0.0001], [0.0, 0.0, 0.0, 1.0]]
)
USB_PORT = "/sys/devices/pci0000:00/0000:00:14.0/usb2/2-{index}/2-{index}:1.0/video4linux/video{node}"
LISTING_ERROR = "Cannot open '/dev/video{node} Last Error: No such file or directory"
NULL_FRAME_ERROR = 'null pointer passed for argument "frame_ref"'
POWER_STATE_ERROR = "failed to set power state"
BUSY_ERROR = "xioctl(VIDIOC_S_FMT) failed, errno=16 Last Error: Device or resource busy"
EXPOSURE_START_US = 33_000.0  # the fake's auto-exposure starts here and converges ...
EXPOSURE_END_US = 8_000.0  # ... to this,
EXPOSURE_STEPS = 8  # ... in this many frames


class Token(str):
    """An SDK enum value: ``str(rs.option.depth_units)`` is ``"option.depth_units"``."""


def _tokens(kind: str, names: str) -> SimpleNamespace:
    return SimpleNamespace(**{name: Token(f"{kind}.{name}") for name in names.split()})


@dataclass(frozen=True)
class FakeBooth:
    """What the fake SDK's bus holds and how its devices misbehave (every field by serial).

    ``faults``: VANISH unplugs the camera for good after ``after_frames`` frames of a pipeline,
    TIMEOUT stops its frames after ``after_frames`` (it stays listed), MISSING never lists it;
    ``usb_state``: the JSON file of run-time faults (module docstring); ``reset_log``: a file that
    gets one line per ``hardware_reset``; ``start_log``: one line per ``pipeline.start`` and
    ``stop``; ``hang_on_stop``: ``stop()`` never returns; ``crash_on_start``: ``start()`` kills
    the process; ``start_errors``: the RuntimeError message every start raises;
    ``power_state_failures``: that many starts fail with "failed to set power state" (until a
    ``hardware_reset``); ``usb_types``: the link (default "3.2"); ``ports``: physical ports
    (default: all on one controller); ``missing_color_every``: every k-th frameset lacks colour
    (1: none has colour); ``depth_only``: no colour sensor at all; ``temperature_errors``:
    reading the temperature raises; ``blocking_wait``: while unplugged, ``try_wait_for_frames``
    ignores its timeout (a lost DDS device) until the camera is back; ``wedged_wait``: once
    unplugged, the wait never returns, even after the camera is back (until the state file says
    ``"release": true``, so a test can end the thread); ``exposure_metadata``:
    frames report an actual exposure that converges over :data:`EXPOSURE_STEPS` frames;
    ``read_only_options``: options every sensor reports read-only (a DDS device's depth units);
    ``dds``: cameras listed as served over DDS (connection type "DDS", a topic root as port).
    """

    serials: tuple[str, ...] = BOOTH_SERIALS
    faults: tuple[Fault, ...] = ()
    usb_state: str | None = None
    reset_log: str | None = None
    start_log: str | None = None
    hang_on_stop: tuple[str, ...] = ()
    crash_on_start: tuple[str, ...] = ()
    start_errors: tuple[tuple[str, str], ...] = ()
    power_state_failures: tuple[tuple[str, int], ...] = ()
    usb_types: tuple[tuple[str, str], ...] = ()
    ports: tuple[tuple[str, str], ...] = ()
    missing_color_every: tuple[tuple[str, int], ...] = ()
    depth_only: tuple[str, ...] = ()
    temperature_errors: tuple[str, ...] = ()
    blocking_wait: tuple[str, ...] = ()
    wedged_wait: tuple[str, ...] = ()
    exposure_metadata: bool = False
    read_only_options: tuple[str, ...] = ()
    dds: tuple[str, ...] = ()


def fake_images(serial: str) -> tuple[np.ndarray, np.ndarray]:
    """Depth (uint16) and colour (uint8 RGB) images that differ per camera."""
    width, height = FAKE_SIZE
    seed = int(serial[-4:])
    depth = (800 + seed % 97 + np.add.outer(np.arange(height), np.arange(width)) % 200).astype(np.uint16)
    color = np.zeros((height, width, 3), dtype=np.uint8)
    color[..., 1] = (seed * 7) % 256
    color[..., 0] = np.arange(width, dtype=np.uint8)[None, :]
    return depth, color


class FakeFrame:
    """A frame; one built without an image is the SDK's null frame (falsy, ``get_data`` raises)."""

    def __init__(self, image: np.ndarray | None, stamp_ms: float = 0.0, number: int = 0,
                 exposure_us: float | None = None) -> None:
        self.image, self.stamp_ms, self.number, self.exposure_us = image, stamp_ms, number, exposure_us

    def __bool__(self) -> bool:
        return self.image is not None

    def get_data(self) -> np.ndarray:
        if self.image is None:
            raise RuntimeError(NULL_FRAME_ERROR)
        return self.image

    def get_timestamp(self) -> float:
        return self.stamp_ms

    def get_frame_number(self) -> int:
        return self.number

    def get_frame_timestamp_domain(self) -> Token:
        return Token("timestamp_domain.hardware_clock")

    def supports_frame_metadata(self, key: Token) -> bool:
        return self.exposure_us is not None and key.endswith("actual_exposure")

    def get_frame_metadata(self, key: Token) -> float:
        if not self.supports_frame_metadata(key):
            raise RuntimeError(f"metadata {key} is not supported")
        assert self.exposure_us is not None
        return self.exposure_us


class FakeFrameset:
    def __init__(self, depth: FakeFrame, color: FakeFrame) -> None:
        self.depth, self.color = depth, color

    def size(self) -> int:
        return int(bool(self.depth)) + int(bool(self.color))

    def get_depth_frame(self) -> FakeFrame:
        return self.depth

    def get_color_frame(self) -> FakeFrame:
        return self.color


class FakeStreamProfile:
    def __init__(self, kind: str) -> None:
        self.kind = kind

    def as_video_stream_profile(self) -> FakeStreamProfile:
        return self

    def get_intrinsics(self) -> SimpleNamespace:
        width, height = FAKE_SIZE
        model = "brown_conrady" if self.kind == "depth" else "inverse_brown_conrady"
        return SimpleNamespace(
            width=width, height=height, fx=300.0, fy=301.0, ppx=width / 2, ppy=height / 2,
            model=Token(f"distortion.{model}"), coeffs=[0.01, -0.02, 0.0, 0.0, 0.001],
        )

    def get_extrinsics_to(self, other: FakeStreamProfile) -> SimpleNamespace:
        matrix = COLOR_FROM_DEPTH if (self.kind, other.kind) == ("depth", "color") else np.eye(4)
        return SimpleNamespace(rotation=matrix[:3, :3].T.ravel().tolist(), translation=matrix[:3, 3].tolist())

    def fps(self) -> int:
        return 30


class FakePipelineProfile:
    def get_stream(self, stream: Token) -> FakeStreamProfile:
        return FakeStreamProfile(stream.rsplit(".", 1)[-1])


class FakeSensor:
    def __init__(self, rs: FakeRealSense, serial: str, kind: str) -> None:
        self.rs, self.serial, self.kind = rs, serial, kind

    def is_depth_sensor(self) -> bool:
        return self.kind == "depth"

    def is_color_sensor(self) -> bool:
        return self.kind == "color"

    def supports(self, option: Token) -> bool:
        return option in vars(self.rs.option).values()

    def is_option_read_only(self, option: Token) -> bool:
        return option.rsplit(".", 1)[-1] in self.rs.spec.read_only_options

    def set_option(self, option: Token, value: float) -> None:
        name = option.rsplit(".", 1)[-1]
        if name in self.rs.spec.read_only_options:
            raise RuntimeError(f"option is read-only: {name}")
        self.rs.options_set.append((self.serial, name, value))

    def get_option(self, option: Token) -> float:
        name = option.rsplit(".", 1)[-1]
        if name.endswith("temperature"):
            if self.serial in self.rs.spec.temperature_errors:
                raise RuntimeError("hwmon command 0x7a( 0 0 0 0 ) failed (response -7= HW not ready)")
            return FAKE_TEMPERATURE_C
        return FAKE_DEPTH_SCALE if name == "depth_units" else 0.0

    def as_depth_sensor(self) -> FakeSensor:
        return self

    def get_depth_scale(self) -> float:
        return FAKE_DEPTH_SCALE


class FakeDevice:
    def __init__(self, rs: FakeRealSense, serial: str, complete: bool) -> None:
        self.rs, self.serial = rs, serial
        color = complete and serial not in rs.spec.depth_only
        self.sensors = [FakeSensor(rs, serial, "depth")] + ([FakeSensor(rs, serial, "color")] if color else [])

    def get_info(self, key: Token) -> str:
        name = key.rsplit(".", 1)[-1]
        state = self.rs.state()
        fails = (name == "serial_number" and self.serial in state.get("listing_error", ())) or (
            name == "firmware_version" and self.serial in state.get("info_error", ()))
        if fails:
            raise RuntimeError(LISTING_ERROR.format(node=2 * self.rs.spec.serials.index(self.serial)))
        index = self.rs.spec.serials.index(self.serial)
        values = {
            "serial_number": self.serial,
            "name": "Intel RealSense D415",
            "firmware_version": "05.16.00.01",
            "product_id": "0AD3",
            "usb_type_descriptor": dict(self.rs.spec.usb_types).get(self.serial, "3.2"),
            "physical_port": dict(self.rs.spec.ports).get(self.serial, USB_PORT.format(index=index + 1, node=2 * index))
            if self.serial not in self.rs.spec.dds else f"realsense/D415_{self.serial}",
            "connection_type": "DDS" if self.serial in self.rs.spec.dds else "USB",
        }
        return values[name]

    def supports(self, key: Token) -> bool:
        return True

    def query_sensors(self) -> list[FakeSensor]:
        return self.sensors

    def first_depth_sensor(self) -> FakeSensor:
        return self.sensors[0]

    def hardware_reset(self) -> None:
        self.rs.resets.append(self.serial)
        self.rs.power_failures_left[self.serial] = 0
        self.rs.log(self.rs.spec.reset_log, self.serial)


class FakeDeviceList:
    """``rs.device_list``: devices are created when indexed."""

    def __init__(self, rs: FakeRealSense, listed: list[tuple[str, bool]]) -> None:
        self.rs, self.listed = rs, listed

    def __len__(self) -> int:
        return len(self.listed)

    def __getitem__(self, index: int) -> FakeDevice:
        serial, complete = self.listed[index]
        return FakeDevice(self.rs, serial, complete)


class FakeContext:
    def __init__(self, rs: FakeRealSense, settings: str | None = None) -> None:
        self.rs, self.settings = rs, settings

    def query_devices(self) -> FakeDeviceList:
        state = self.rs.state()
        gone = self.rs.gone() | {f.serial for f in self.rs.spec.faults if f.kind == FaultKind.MISSING}
        incomplete = set(state.get("incomplete", ()))
        return FakeDeviceList(self.rs, [(s, s not in incomplete) for s in self.rs.spec.serials if s not in gone])


class FakeConfig:
    def __init__(self) -> None:
        self.serial = ""
        self.streams: list[tuple[str, int, int, str, int]] = []

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, stream: Token, width: int, height: int, fmt: Token, fps: int) -> None:
        self.streams.append((stream, width, height, fmt, fps))


class FakePipeline:
    """An rs.pipeline: start, try_wait_for_frames, stop. Deliberately without wait_for_frames."""

    def __init__(self, rs: FakeRealSense, context: FakeContext) -> None:
        self.rs, self.context = rs, context
        self.serial = ""
        self.fps = 30
        self.started_s = 0.0
        self.next_index = 0  # the index (from the start) of the next frameset to deliver
        self.delivered = 0

    def start(self, config: FakeConfig) -> FakePipelineProfile:
        serial = config.serial
        self.rs.log(self.rs.spec.start_log, f"start {serial}")
        if serial in self.rs.spec.crash_on_start:
            os._exit(128 + signal.SIGSEGV)  # librealsense segfaulting in start(), as a shell reports it
        errors = dict(self.rs.spec.start_errors)
        if serial in errors:
            raise RuntimeError(errors[serial])
        if serial in self.rs.state().get("busy", ()):
            raise RuntimeError(BUSY_ERROR)
        if self.rs.power_failures_left.get(serial, 0) > 0:
            self.rs.power_failures_left[serial] -= 1
            raise RuntimeError(POWER_STATE_ERROR)
        if serial not in {d.serial for d in self.context.query_devices()}:
            raise RuntimeError("No device connected")
        usb_type = dict(self.rs.spec.usb_types).get(serial, "3.2")
        wants_color = any(stream.endswith("color") for stream, *_ in config.streams)
        if wants_color and serial in self.rs.spec.depth_only:
            raise RuntimeError("Couldn't resolve requests")
        if any((width, height) != FAKE_SIZE for _, width, height, _, _ in config.streams) or usb_type.startswith("2"):
            raise RuntimeError("Couldn't resolve requests")  # a USB 2 link offers no such profile
        self.serial = serial
        self.fps = config.streams[0][4] if config.streams else 30
        self.started_s = time.monotonic()
        return FakePipelineProfile()

    def _lost(self) -> bool:
        fault = next((f for f in self.rs.spec.faults if f.serial == self.serial), None)
        if fault is not None and self.delivered >= fault.after_frames:
            if fault.kind == FaultKind.VANISH:
                self.rs.unplugged.add(self.serial)
            return True
        return self.serial in self.rs.gone() or self.serial in self.rs.state().get("stalled", ())

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, FakeFrameset]:
        timeout_s = timeout_ms / 1000.0
        if self._lost():
            if self.serial in self.rs.spec.wedged_wait:
                while not self.rs.state().get("release"):  # wedged inside the SDK
                    time.sleep(0.05)
                return False, FakeFrameset(FakeFrame(None), FakeFrame(None))
            if self.serial in self.rs.spec.blocking_wait:
                while self.serial in self.rs.gone():  # a lost DDS device: the wait ignores its timeout
                    time.sleep(0.05)
                return False, FakeFrameset(FakeFrame(None), FakeFrame(None))
            time.sleep(timeout_s)
            return False, FakeFrameset(FakeFrame(None), FakeFrame(None))
        now = time.monotonic()
        due = self.started_s + (self.next_index + 1) / self.fps
        if due - now > timeout_s:
            time.sleep(timeout_s)
            return False, FakeFrameset(FakeFrame(None), FakeFrame(None))
        if due > now:
            time.sleep(due - now)
        else:  # the reader fell behind: the pipeline kept only the newest frameset
            self.next_index = max(self.next_index, int((now - self.started_s) * self.fps) - 1)
        index = self.next_index
        self.next_index += 1
        self.delivered += 1
        return True, self._frameset(index)

    def _frameset(self, index: int) -> FakeFrameset:
        depth, color = fake_images(self.serial)
        stamp = 1000.0 + 1000.0 * index / self.fps
        number = 100 + index
        exposure = None
        if self.rs.spec.exposure_metadata:
            progress = min(1.0, index / EXPOSURE_STEPS)
            exposure = EXPOSURE_START_US + (EXPOSURE_END_US - EXPOSURE_START_US) * progress
        every = dict(self.rs.spec.missing_color_every).get(self.serial, 0)
        has_color = not (every and index % every == 0)
        color_frame = FakeFrame(color, stamp + 0.5, number, exposure) if has_color else FakeFrame(None)
        return FakeFrameset(FakeFrame(depth, stamp, number, exposure), color_frame)

    def stop(self) -> None:
        self.rs.log(self.rs.spec.start_log, f"stop {self.serial}")
        if self.serial in self.rs.spec.hang_on_stop:
            threading.Event().wait()  # librealsense's stop() deadlock: only the supervisor's kill ends it


class FakeRealSense:
    """The part of the pyrealsense2 module the live backend uses."""

    def __init__(self, spec: FakeBooth) -> None:
        self.spec = spec
        self.stream = _tokens("stream", "depth color")
        self.format = _tokens("format", "z16 rgb8")
        self.option = _tokens(
            "option", "depth_units visual_preset emitter_enabled inter_cam_sync_mode asic_temperature"
        )
        self.camera_info = _tokens(
            "camera_info",
            "serial_number name firmware_version product_id usb_type_descriptor physical_port connection_type",
        )
        self.frame_metadata_value = _tokens("frame_metadata_value", "actual_exposure")
        self.rs400_visual_preset = SimpleNamespace(custom=0, default=1, hand=2, high_accuracy=3, high_density=4)
        self.unplugged: set[str] = set()
        self.options_set: list[tuple[str, str, float]] = []
        self.resets: list[str] = []
        self.power_failures_left = dict(spec.power_state_failures)
        self._state: dict[str, Any] = {}
        self._state_stamp: float | None = None
        self._lock = threading.Lock()

    def state(self) -> dict[str, Any]:
        """The run-time faults of ``usb_state`` (re-read when the file changed)."""
        path = self.spec.usb_state
        if not path or not os.path.exists(path):
            return {}
        stamp = os.stat(path).st_mtime_ns
        with self._lock:
            if stamp != self._state_stamp:
                with open(path, encoding="utf-8") as state:
                    text = state.read()
                self._state = json.loads(text) if text.strip() else {}
                self._state_stamp = stamp
            return self._state

    def gone(self) -> set[str]:
        return self.unplugged | set(self.state().get("unplugged", ()))

    def log(self, path: str | None, line: str) -> None:
        if path:
            with self._lock, open(path, "a", encoding="utf-8") as log:
                log.write(line + "\n")

    def context(self, settings: str | None = None) -> FakeContext:
        return FakeContext(self, settings)

    def config(self) -> FakeConfig:
        return FakeConfig()

    def pipeline(self, context: FakeContext) -> FakePipeline:
        return FakePipeline(self, context)


def fake_rs(spec: FakeBooth) -> FakeRealSense:
    """The rs_loader of the tests: ``functools.partial(fake_rs, spec)`` pickles into the camera process."""
    return FakeRealSense(spec)


def no_sdk() -> Any:
    raise ImportError("No module named 'pyrealsense2'")


def write_state(path: str | os.PathLike[str], **state: Any) -> None:
    """Replace the run-time faults (``unplugged=[...]`` etc.) atomically: the camera process may read at any time."""
    temporary = f"{path}.tmp"
    with open(temporary, "w", encoding="utf-8") as handle:
        json.dump(state, handle)
    os.replace(temporary, path)
