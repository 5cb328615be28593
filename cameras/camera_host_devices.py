"""Live RealSense devices served over DDS: this host's USB cameras, or the cameras of another DDS domain.

Each camera streams continuously at one profile (depth z16 and colour rgb8 at the booth's capture
resolution and rate) with sensor-level streaming and frame callbacks; every frame is published as it
arrives, with its own timestamp, timestamp domain, frame number and the frame metadata librealsense
reports, and the camera is announced with its serial, name, firmware, product line, intrinsics,
depth units and depth-to-colour extrinsic as the SDK reports them.

Cameras come and go: a camera that disappears (unplugged, or its DDS host gone) is disconnected at
once on the served domain, and one that appears (again) is opened and announced, without a restart.

The relay (``source_domain``) reads the devices another DDS domain lists through the same
pyrealsense2 path as USB cameras: it bridges networks, and it is how this code runs against the real
SDK on machines without cameras. For USB cameras the host applies the profile's visual preset, then
its depth units, then the emitter (a preset resets the depth units); a relayed camera's options are
its own host's, and are left alone.
"""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cameras.camera_host_server import DdsCameraServer, ServedCamera, ServedFrame
from cameras.dds import DISCOVERY_TIMEOUT_S, DdsError, dds_context_json, is_dds_device
from cameras.errors import CameraConfigError
from cameras.interface import StreamProfile
from cameras.playback import device_info, enum_name, extrinsic, intrinsics_of

NS_PER_MS = 1_000_000
RESCAN_S = 1.0  # how often the host looks for cameras that appeared or fell silent
SILENT_AFTER_S = 5.0  # a streaming camera without a frame for this long is reported (once)
OPTION_TOLERANCE = 1e-6  # option values are float32 in the SDK: depth units 0.001 reads back 0.0010000000474


def _rs() -> Any:
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK stays out of modules that don't need it

    return rs


def _metadata_keys(rs: Any) -> list[tuple[Any, str]]:
    """Every frame metadata field with the name librealsense's DDS transport knows it by.

    librealsense names them from the enum ("FRAME_COUNTER" -> "Frame Counter", each word capitalised).
    """
    return [(value, " ".join(word.capitalize() for word in name.split("_")))
            for name, value in rs.frame_metadata_value.__members__.items()]


def _profile_text(profile: Any) -> str:
    video = profile.as_video_stream_profile()
    return f"{video.width()}x{video.height()}@{profile.fps()} {enum_name(profile.format())}"


def _find_profile(sensor: Any, stream: Any, fmt: Any, width: int, height: int, fps: int) -> Any | None:
    for profile in sensor.get_stream_profiles():
        if profile.stream_type() != stream or profile.format() != fmt or profile.fps() != fps:
            continue
        video = profile.as_video_stream_profile()
        if (video.width(), video.height()) == (width, height):
            return profile
    return None


def _offered(sensor: Any, stream: Any) -> str:
    profiles = sorted({_profile_text(p) for p in sensor.get_stream_profiles() if p.stream_type() == stream})
    return ", ".join(profiles) or "none"


@dataclass
class SourceCamera:
    """One source device streaming into its DDS server: its sensors, chosen profiles and server."""

    serial: str
    device: Any
    depth_sensor: Any
    depth_profile: Any
    color_sensor: Any | None
    color_profile: Any | None
    served: ServedCamera
    server: DdsCameraServer | None = None
    started: list[Any] = field(default_factory=list)
    frames: int = 0  # published so far
    seen_frames: int = 0  # at the supervisor's last look
    silent_s: float = 0.0


class DeviceHost:
    """Serves the devices of a librealsense context (USB, or DDS ``source_domain``) on DDS ``domain``."""

    def __init__(self, serials: Sequence[str] | None, participant: Any, profile: StreamProfile,
                 source_domain: int | None, warn: Callable[[str], None], host_name: str | None = None) -> None:
        self.rs = _rs()
        self.host_name = host_name
        self.wanted = list(dict.fromkeys(serials)) if serials else None
        self.participant = participant
        self.profile = profile
        self.relay = source_domain is not None
        self.source = (self.rs.context(dds_context_json(source_domain, "booth camera-host relay"))
                       if source_domain is not None else self.rs.context(json.dumps({"dds": {"enabled": False}})))
        self.where = f"DDS domain {source_domain}" if source_domain is not None else "USB"
        self.warn = warn
        self.cameras: dict[str, SourceCamera] = {}
        self._gone: set[str] = set()
        self._refused: set[str] = set()  # listed cameras that could not be served: tried again once they return
        self._lock = threading.Lock()
        self._metadata = _metadata_keys(self.rs)
        self.source.set_devices_changed_callback(self._on_devices_changed)

    # ---------------------------------------------------------------- discovery

    def _listed(self) -> dict[str, Any]:
        """The source context's devices of the right kind (DDS for a relay, USB otherwise) by serial."""
        listed = {}
        for device in self.source.query_devices():
            try:
                if is_dds_device(device) != self.relay:
                    continue
                serial = device.get_info(self.rs.camera_info.serial_number)
            except RuntimeError:
                continue  # a device re-enumerating raises on get_info; it is seen on a later scan
            if self.wanted is None or serial in self.wanted:
                listed[serial] = device
        return listed

    def wait_for_cameras(self, timeout_s: float = DISCOVERY_TIMEOUT_S) -> dict[str, Any]:
        """The wanted cameras listed within ``timeout_s`` (all of them as soon as they are there; without a
        list, whatever is listed after discovery settles). DdsError naming them if none is found."""
        deadline = threading.Event()
        timer = threading.Timer(timeout_s, deadline.set)
        timer.start()
        try:
            listed = self._listed()
            while not deadline.wait(0.2):
                listed = self._listed()
                if self.wanted is not None and set(listed) == set(self.wanted):
                    break
                if self.wanted is None and listed and not self.relay:
                    break  # USB devices are listed at once; DDS ones trickle in during discovery
        finally:
            timer.cancel()
        if not listed:
            named = f"cameras {', '.join(self.wanted)}" if self.wanted else "no RealSense camera"
            raise DdsError(f"{named}: not found on {self.where} within {timeout_s:.0f} s")
        for serial in (self.wanted or []):
            if serial not in listed:
                self.warn(f"camera {serial} not found on {self.where}: it is served once it appears")
        return listed

    def _on_devices_changed(self, event: Any) -> None:
        # an SDK thread: note who left, the supervisor acts on it
        with self._lock:
            for serial, camera in self.cameras.items():
                try:
                    removed = event.was_removed(camera.device)
                except RuntimeError:
                    removed = True
                if removed:
                    self._gone.add(serial)

    # ---------------------------------------------------------------- opening and streaming

    def _describe(self, serial: str, device: Any) -> SourceCamera:
        rs, profile = self.rs, self.profile
        sensors = list(device.query_sensors())
        depth_sensor = next((s for s in sensors if s.is_depth_sensor()), None)
        if depth_sensor is None:
            raise CameraConfigError(serial, "has no depth sensor")
        if not self.relay:
            self._configure(serial, depth_sensor)
        depth = _find_profile(depth_sensor, rs.stream.depth, rs.format.z16, profile.depth_width,
                              profile.depth_height, profile.fps)
        if depth is None:
            raise CameraConfigError(serial, f"has no depth z16 {profile.depth_width}x{profile.depth_height}@"
                                            f"{profile.fps} (it offers {_offered(depth_sensor, rs.stream.depth)})")
        color_sensor = next((s for s in sensors if s is not depth_sensor and any(
            p.stream_type() == rs.stream.color for p in s.get_stream_profiles())), None)
        color = None
        if color_sensor is not None:
            color = _find_profile(color_sensor, rs.stream.color, rs.format.rgb8, profile.color_width,
                                  profile.color_height, profile.fps)
            if color is None:
                raise CameraConfigError(serial, f"has no colour rgb8 {profile.color_width}x{profile.color_height}@"
                                                f"{profile.fps} (it offers {_offered(color_sensor, rs.stream.color)})")
        else:
            self.warn(f"camera {serial} has no colour sensor: it is served depth only")
        info = device_info(rs, device)
        line = (device.get_info(rs.camera_info.product_line)
                if device.supports(rs.camera_info.product_line) else "")
        served = ServedCamera(
            info, intrinsics_of(depth), float(depth_sensor.as_depth_sensor().get_depth_scale()),
            intrinsics_of(color) if color is not None else None,
            extrinsic(depth, color) if color is not None else np.eye(4), profile.fps, line,
        )
        return SourceCamera(serial, device, depth_sensor, depth, color_sensor, color, served)

    def _configure(self, serial: str, sensor: Any) -> None:
        """The profile's options on a USB camera, the preset first: setting a preset resets the depth units."""
        rs, profile = self.rs, self.profile
        settings: list[tuple[Any, float]] = []
        if profile.visual_preset is not None:
            preset = getattr(rs.rs400_visual_preset, profile.visual_preset, None)
            if preset is None:
                raise CameraConfigError(serial, f"unknown visual preset {profile.visual_preset!r}")
            settings.append((rs.option.visual_preset, float(int(preset))))
        settings.append((rs.option.depth_units, profile.depth_units_m))
        settings.append((rs.option.emitter_enabled, 1.0 if profile.emitter else 0.0))
        for option, value in settings:
            if not sensor.supports(option):
                continue
            try:
                if abs(sensor.get_option(option) - value) > OPTION_TOLERANCE:
                    sensor.set_option(option, value)
            except RuntimeError as error:
                raise CameraConfigError(serial, f"cannot set {option} to {value}: {error}") from error

    def _callback(self, camera: SourceCamera, stream: str) -> Any:
        metadata_keys = self._metadata

        def on_frame(frame: Any) -> None:
            server = camera.server
            if server is None:
                return
            stamp_ns = round(frame.get_timestamp() * NS_PER_MS)
            number = int(frame.get_frame_number())
            metadata = {name: int(frame.get_frame_metadata(key)) for key, name in metadata_keys
                        if frame.supports_frame_metadata(key)}
            pixels = np.asanyarray(frame.get_data())
            domain = int(frame.get_frame_timestamp_domain())
            if stream == "depth":
                served = ServedFrame(depth=pixels, depth_timestamp_ns=stamp_ns, depth_frame_number=number,
                                     timestamp_domain=domain, depth_metadata=metadata)
            else:
                served = ServedFrame(depth=None, depth_timestamp_ns=0, depth_frame_number=0, color=pixels,
                                     color_timestamp_ns=stamp_ns, color_frame_number=number,
                                     timestamp_domain=domain, color_metadata=metadata)
            try:
                server.publish(served)
                camera.frames += 1
            except (RuntimeError, DdsError) as error:
                self.warn(f"camera {camera.serial}: a {stream} frame could not be published: {error}")

        return on_frame

    def _open(self, serial: str, device: Any) -> None:
        camera = self._describe(serial, device)
        camera.server = DdsCameraServer(self.participant, camera.served, self.host_name)
        try:
            for sensor, profile, stream in ((camera.depth_sensor, camera.depth_profile, "depth"),
                                            (camera.color_sensor, camera.color_profile, "color")):
                if sensor is None:
                    continue
                sensor.open(profile)
                sensor.start(self._callback(camera, stream))
                camera.started.append(sensor)
        except RuntimeError as error:
            self._close(camera, announce=False)
            raise CameraConfigError(serial, f"cannot start streaming: {error}") from error
        with self._lock:
            self.cameras[serial] = camera
            self._gone.discard(serial)

    def _close(self, camera: SourceCamera, announce: bool = True) -> None:
        for sensor in camera.started:
            for step in (sensor.stop, sensor.close):
                with contextlib.suppress(RuntimeError):  # an unplugged camera's sensors refuse: nothing to stop
                    step()
        camera.started.clear()
        server, camera.server = camera.server, None
        if server is not None and announce:
            server.disconnect()

    # ---------------------------------------------------------------- the host's life

    def open_all(self, listed: dict[str, Any]) -> list[DdsCameraServer]:
        """Open and start every listed camera; a camera that fails is reported and left out (one bad camera
        never stops the others); DdsError if none could be opened."""
        failures = {}
        for serial, device in listed.items():
            try:
                self._open(serial, device)
            except (CameraConfigError, RuntimeError) as error:
                failures[serial] = error
                self._refused.add(serial)
                self.warn(str(error) if isinstance(error, CameraConfigError) else f"camera {serial}: {error}")
        if not self.cameras:
            details = "; ".join(str(error) for error in failures.values())
            raise DdsError(f"no camera on {self.where} could be served: {details}")
        return [camera.server for camera in self.cameras.values() if camera.server is not None]

    def supervise(self, stop: threading.Event) -> None:
        """Until ``stop``: disconnect cameras that left, open and announce cameras that (re)appeared."""
        while not stop.wait(RESCAN_S):
            with self._lock:
                gone, self._gone = self._gone, set()
                leaving = [self.cameras.pop(serial) for serial in gone if serial in self.cameras]
            for camera in leaving:
                self.warn(f"camera {camera.serial} left {self.where}: disconnected")
                self._close(camera)
            self._check_silence()
            listed = self._listed()
            self._refused &= set(listed)
            for serial, device in listed.items():
                if serial in self.cameras or serial in self._refused:
                    continue
                try:
                    self._open(serial, device)
                except (CameraConfigError, RuntimeError) as error:
                    self._refused.add(serial)
                    self.warn(f"camera {serial} appeared on {self.where} but cannot be served: {error}")
                    continue
                server = self.cameras[serial].server
                if server is not None:
                    server.broadcast()
                    self.warn(f"camera {serial} appeared on {self.where}: served")

    def _check_silence(self) -> None:
        for camera in list(self.cameras.values()):
            if camera.frames != camera.seen_frames:
                if camera.silent_s >= SILENT_AFTER_S:
                    self.warn(f"camera {camera.serial} sends frames again")
                camera.seen_frames, camera.silent_s = camera.frames, 0.0
                continue
            camera.silent_s += RESCAN_S
            if camera.silent_s == SILENT_AFTER_S:
                self.warn(f"camera {camera.serial} sent no frame for {SILENT_AFTER_S:.0f} s")

    def close(self) -> None:
        with self._lock:
            cameras, self.cameras = list(self.cameras.values()), {}
        for camera in cameras:
            self._close(camera)
