"""One camera served over DDS with pyrealdds: its description, its streams and the publishing of frames.

A :class:`DdsCameraServer` announces a :class:`ServedCamera` (serial, name, firmware, product line,
depth and colour intrinsics with distortion, depth units, depth-to-colour extrinsic) as a librealsense
DDS device with one depth stream (z16) and, when the camera has colour, one colour stream (rgb8), each
with exactly one profile: the one the host streams. Frames go out with their timestamp, frame number,
timestamp domain and depth units in the stream metadata, so a librealsense client sees them as a
live camera's.

pyrealdds takes image data as ``list[int]`` only: converting an 848x480 depth image that way costs
12-30 ms (a bytearray 12 ms, a list 30 ms, a memoryview 35 ms on these machines). The image message's
data is a buffer the message owns, so each stream keeps one message sized once and copies every new
image into its buffer (0.1 ms). That relies on pyrealdds exposing the buffer itself; :class:`_ImageBuffer`
checks it does when it is made and falls back to the slow assignment if not.
"""

from __future__ import annotations

import ctypes
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.camera_model import Distortion, Intrinsics
from cameras.dds import DEVICE_INFO_HOST_KEY, DdsError, product_line_of, serving_host_name, topic_root
from cameras.recording import DeviceInfo, Recording

DEPTH_STREAM = "Depth"  # librealsense maps stream names to types and indices ("Infrared_1" -> index 1)
COLOR_STREAM = "Color"
DEPTH_SENSOR = "Stereo Module"  # the D4xx sensor names librealsense reports
COLOR_SENSOR = "RGB Camera"
DEPTH_UNITS_OPTION = "Depth Units"
TIMESTAMP_DOMAIN_HARDWARE_CLOCK = 0  # rs2_timestamp_domain values, as the metadata header carries them
TIMESTAMP_DOMAIN_SYSTEM_TIME = 1
TIMESTAMP_DOMAIN_GLOBAL_TIME = 2
TIMESTAMP_DOMAINS = {"hardware_clock": 0, "system_time": 1, "global_time": 2}
DISCONNECT_ACK_TIMEOUT_S = 1.0  # how long a disconnect waits for clients to acknowledge it
REPLY_DELAY_S = 0.05  # see DdsCameraServer._on_control


def pyrealdds() -> Any:
    from pyrealsense2 import pyrealdds as dds  # noqa: PLC0415 - the SDK stays out of modules that don't need it

    return dds


@dataclass(frozen=True, slots=True, eq=False)
class ServedCamera:
    """What a camera host announces for one camera: device info, streams' intrinsics, depth units
    (metres per z16 unit), ``color_from_depth`` (4, 4) metres, and the rate it publishes at (frames per
    second). ``color_intrinsics`` is None for a depth-only camera. ``product_line`` defaults to the one
    the name implies (recordings do not keep it)."""

    device: DeviceInfo
    depth_intrinsics: Intrinsics
    depth_scale: float
    color_intrinsics: Intrinsics | None
    color_from_depth: np.ndarray
    fps: int
    product_line: str = ""

    @property
    def serial(self) -> str:
        return self.device.serial

    @property
    def line(self) -> str:
        return self.product_line or product_line_of(self.device.name)

    @classmethod
    def of_recording(cls, recording: Recording, fps: int) -> ServedCamera:
        """The camera that made ``recording``, served at ``fps``."""
        return cls(
            recording.device,
            recording.depth_intrinsics,
            recording.depth_scale,
            recording.color_intrinsics,
            recording.color_from_depth,
            fps,
        )


@dataclass(frozen=True, slots=True, eq=False)
class ServedFrame:
    """One frameset to publish: depth (H, W) uint16 in the camera's depth units, colour (H, W, 3) rgb8 or
    None, each with its timestamp (ns in ``timestamp_domain``) and frame number, and frame metadata by
    librealsense's names (``"Frame Counter"``, ``"Actual Exposure"``, ...; integers)."""

    depth: np.ndarray | None
    depth_timestamp_ns: int
    depth_frame_number: int
    color: np.ndarray | None = None
    color_timestamp_ns: int = 0
    color_frame_number: int = 0
    timestamp_domain: int = TIMESTAMP_DOMAIN_SYSTEM_TIME
    depth_metadata: dict[str, int] = field(default_factory=dict)
    color_metadata: dict[str, int] = field(default_factory=dict)


_DISTORTIONS = {
    Distortion.NONE: "none",
    Distortion.BROWN_CONRADY: "brown",
    Distortion.MODIFIED_BROWN_CONRADY: "modified_brown",
    Distortion.INVERSE_BROWN_CONRADY: "inverse_brown",
}


def _video_intrinsics(dds: Any, intrinsics: Intrinsics, serial: str, stream: str) -> Any:
    model = _DISTORTIONS.get(intrinsics.model)
    if model is None:
        raise DdsError(
            f"camera {serial}: {stream} distortion model {intrinsics.model.value} cannot be served over DDS "
            f"(librealsense's DDS transport carries {', '.join(d.value for d in _DISTORTIONS)})"
        )
    served = dds.video_intrinsics()
    served.width, served.height = intrinsics.width, intrinsics.height
    served.principal_point.x, served.principal_point.y = intrinsics.ppx, intrinsics.ppy
    served.focal_length.x, served.focal_length.y = intrinsics.fx, intrinsics.fy
    served.distortion.model = getattr(dds.distortion_model, model)
    served.distortion.coeffs = [float(c) for c in intrinsics.coeffs]
    return served


def _extrinsics(dds: Any, target_from_source: np.ndarray) -> Any:
    served = dds.extrinsics()
    # librealsense keeps rotations column-major
    served.rotation = tuple(float(v) for v in np.asarray(target_from_source)[:3, :3].T.reshape(-1))
    served.translation = tuple(float(v) for v in np.asarray(target_from_source)[:3, 3])
    return served


def _fixed_option(dds: Any, name: str, value: float, description: str) -> Any:
    """An option a client reads and may "set" only to its value: the host fixes it, not the client."""
    return dds.option.from_json([name, value, value, value, 0.0, value, description])


class _ImageBuffer:
    """One stream's reusable image message, with the fastest copy of new pixels into it pyrealdds allows."""

    def __init__(self, dds: Any, width: int, height: int, channels: int, dtype: np.dtype) -> None:
        self.shape = (height, width) if channels == 1 else (height, width, channels)
        self.dtype = np.dtype(dtype)
        self.nbytes = width * height * channels * self.dtype.itemsize
        self.message = dds.message.image()
        self.message.width, self.message.height = width, height
        self.message.data = bytearray(self.nbytes)
        self._address = self._buffer_address()

    def _buffer_address(self) -> int | None:
        """The address of the message's own buffer, if writing there is what the message then holds."""
        view = self.message.data
        if not isinstance(view, memoryview) or view.nbytes != self.nbytes:
            return None
        address = np.frombuffer(view, np.uint8).ctypes.data
        probe = np.arange(min(self.nbytes, 4096), dtype=np.uint8)
        ctypes.memmove(address, probe.ctypes.data, probe.nbytes)
        seen = np.frombuffer(self.message.data, np.uint8)[: probe.nbytes]
        fast = bool(np.array_equal(seen, probe))
        ctypes.memset(address, 0, probe.nbytes)
        return address if fast else None

    @property
    def fast(self) -> bool:
        return self._address is not None

    def fill(self, image: np.ndarray, timestamp: Any) -> Any:
        """The message holding ``image`` (of this stream's shape and type) and ``timestamp``."""
        if image.shape != self.shape or image.dtype != self.dtype:
            raise DdsError(f"an image of {image.shape} {image.dtype} where the stream serves {self.shape} {self.dtype}")
        pixels = np.ascontiguousarray(image)
        if self._address is not None:
            ctypes.memmove(self._address, pixels.ctypes.data, self.nbytes)
        else:
            self.message.data = bytearray(pixels.tobytes())
        self.message.timestamp = timestamp
        return self.message


class _Stream:
    """One served stream: its pyrealdds server and its reusable image message."""

    def __init__(self, server: Any, name: str, encoding: Any, intrinsics: Intrinsics, image: _ImageBuffer) -> None:
        self.server = server
        self.name = name
        self.encoding = encoding
        self.intrinsics = intrinsics
        self.image = image


class DdsCameraServer:
    """A :class:`ServedCamera` served on a pyrealdds ``participant``: :meth:`broadcast` makes it visible,
    :meth:`publish` sends a frameset to whoever reads its streams, :meth:`disconnect` says it is gone.

    ``host`` names the serving machine in the device info (default: this machine's name).
    """

    def __init__(self, participant: Any, camera: ServedCamera, host: str | None = None) -> None:
        dds = pyrealdds()
        self._dds = dds
        self.camera = camera
        self.topic_root = topic_root(camera.device.name, camera.serial)
        self.host = host if host is not None else serving_host_name()
        self._lock = threading.Lock()  # publish, disconnect: one at a time
        self._disconnected = False
        self._streams: dict[str, _Stream] = {}
        servers = [self._depth_stream(dds, camera)]
        if camera.color_intrinsics is not None:
            servers.append(self._color_stream(dds, camera))
        extrinsics = {}
        if camera.color_intrinsics is not None:
            color_from_depth = np.asarray(camera.color_from_depth, dtype=np.float64)
            extrinsics[(DEPTH_STREAM, COLOR_STREAM)] = _extrinsics(dds, color_from_depth)
            extrinsics[(COLOR_STREAM, DEPTH_STREAM)] = _extrinsics(dds, np.linalg.inv(color_from_depth))
        self._server = dds.device_server(participant, self.topic_root)
        try:
            self._server.init(servers, [], extrinsics)
        except RuntimeError as error:
            raise DdsError(f"camera {camera.serial}: pyrealdds refused the device: {error}") from error
        self._server.on_control(self._on_control)
        # Streams publish from now on, read or not. Tracking readers needs pyrealdds' on_readers_changed,
        # which FastDDS calls while it matches a reader: waiting there for the GIL while another thread
        # holds it inside publish_image (which keeps the GIL) deadlocked a client's open-streams in our
        # tests. An unread stream costs its copy into the writer only (see bench/test_dds_publish.py).
        for stream in self._streams.values():
            stream.server.start_streaming(stream.encoding, stream.intrinsics.width, stream.intrinsics.height)

    def _depth_stream(self, dds: Any, camera: ServedCamera) -> Any:
        intrinsics = camera.depth_intrinsics
        server = dds.depth_stream_server(DEPTH_STREAM, DEPTH_SENSOR)
        server.enable_metadata()
        server.init_profiles([dds.video_stream_profile(camera.fps, dds.video_encoding.z16, intrinsics.width,
                                                       intrinsics.height)], 0)
        server.init_options([_fixed_option(dds, DEPTH_UNITS_OPTION, float(camera.depth_scale),
                                           "Number of meters represented by a single depth unit")])
        server.set_intrinsics({_video_intrinsics(dds, intrinsics, camera.serial, "depth")})
        image = _ImageBuffer(dds, intrinsics.width, intrinsics.height, 1, np.dtype(np.uint16))
        self._streams[DEPTH_STREAM] = _Stream(server, DEPTH_STREAM, dds.video_encoding.z16, intrinsics, image)
        return server

    def _color_stream(self, dds: Any, camera: ServedCamera) -> Any:
        intrinsics = camera.color_intrinsics
        assert intrinsics is not None
        server = dds.color_stream_server(COLOR_STREAM, COLOR_SENSOR)
        server.enable_metadata()
        server.init_profiles([dds.video_stream_profile(camera.fps, dds.video_encoding.rgb, intrinsics.width,
                                                       intrinsics.height)], 0)
        server.init_options([])
        server.set_intrinsics({_video_intrinsics(dds, intrinsics, camera.serial, "colour")})
        image = _ImageBuffer(dds, intrinsics.width, intrinsics.height, 3, np.dtype(np.uint8))
        self._streams[COLOR_STREAM] = _Stream(server, COLOR_STREAM, dds.video_encoding.rgb, intrinsics, image)
        return server

    @staticmethod
    def _on_control(_server: Any, control_id: str, _control: Any, _reply: Any) -> bool:
        # librealsense sends `open-streams` before it subscribes; each stream has the one profile it may
        # ask for, so there is nothing to configure, only to answer. Other controls (hw-reset, hwm,
        # dfu) are refused: a served camera cannot do them.
        # librealsense 2.59's client registers its wait for a reply only after its control is written,
        # and drops a reply that comes sooner: on a loaded host about one pipeline start in 40 then
        # timed out. Replying REPLY_DELAY_S late (this DDS thread sleeps, the GIL is free) closes that.
        time.sleep(REPLY_DELAY_S)
        return control_id == "open-streams"

    @property
    def serial(self) -> str:
        return self.camera.serial

    @property
    def fast_images(self) -> bool:
        """Whether images are copied into the messages' own buffers (see the module docstring)."""
        return all(stream.image.fast for stream in self._streams.values())

    def broadcast(self) -> None:
        """Announce the device on the domain (librealsense clients list it about 3 s later)."""
        camera = self.camera
        info = self._dds.message.device_info.from_json({
            "name": camera.device.name,
            "serial": camera.serial,
            "product-line": camera.line,
            "fw-version": camera.device.firmware,
            "topic-root": self.topic_root,
            DEVICE_INFO_HOST_KEY: self.host,
        })
        self._server.broadcast(info)

    def publish(self, frame: ServedFrame) -> int:
        """Publish ``frame``; returns the number of images sent. Images that are None, or whose stream this
        camera lacks, are skipped."""
        sent = 0
        with self._lock:
            if self._disconnected:
                return 0
            depth = self._streams[DEPTH_STREAM]
            if frame.depth is not None:
                metadata = {"depth-units": float(self.camera.depth_scale)}
                sent += self._send(depth, frame.depth, frame.depth_timestamp_ns, frame.depth_frame_number,
                                   frame.timestamp_domain, frame.depth_metadata, metadata)
            color = self._streams.get(COLOR_STREAM)
            if color is not None and frame.color is not None:
                sent += self._send(color, frame.color, frame.color_timestamp_ns, frame.color_frame_number,
                                   frame.timestamp_domain, frame.color_metadata, {})
        return sent

    def _send(self, stream: _Stream, image: np.ndarray, timestamp_ns: int, frame_number: int, domain: int,
              metadata: dict[str, int], header_extra: dict[str, float]) -> int:
        timestamp_ns = int(timestamp_ns)
        stream.server.publish_image(stream.image.fill(image, self._dds.time.from_ns(timestamp_ns)))
        # librealsense holds each image until the metadata with the same timestamp arrives
        self._server.publish_metadata({
            "stream-name": stream.name,
            "header": {"frame-number": int(frame_number), "timestamp": timestamp_ns, "timestamp-domain": domain,
                       **header_extra},
            "metadata": {key: int(value) for key, value in metadata.items()},
        })
        return 1

    def disconnect(self) -> None:
        """Tell clients the device is gone (they drop it at once instead of after a 3 s timeout); idempotent."""
        with self._lock:
            if self._disconnected:
                return
            self._disconnected = True
            for stream in self._streams.values():
                stream.server.stop_streaming()
            self._server.broadcast_disconnect(self._dds.time.from_double(DISCONNECT_ACK_TIMEOUT_S))
