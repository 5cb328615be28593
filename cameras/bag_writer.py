"""Write a Recording as a ROS1 ``.bag`` laid out as librealsense's recorder (SDK <= 2.58) writes it.

The topic layout and message types follow the real D435 recording in ``shared/fixtures``:
``/file_version``, ``/device_0/info``, per sensor ``info`` and ``option/<name>/{value,description}``,
per stream ``info``, ``info/camera_info``, ``image/data``, ``image/metadata`` and ``tf/0``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from calibration.camera_model import Intrinsics
from cameras.container import LEAD_FRAMES_TOPIC, lead_frames_for, with_lead_frames
from cameras.errors import RecordingError
from cameras.realsense_layout import (
    BAG_FILE_VERSION,
    COLOR_SENSOR_NAME,
    DEPTH_SENSOR_NAME,
    DISTORTION_NAMES,
    TIMESTAMP_DOMAIN_NAMES,
)
from cameras.recording import Recording, StreamFrames

# realsense_msgs/StreamInfo exactly as librealsense stores it, so its md5 matches real files
STREAM_INFO_MSGDEF = (
    "# This message defines meta information for a stream\n"
    "# The stream type is expressed in the topic name\n\n"
    "uint32 fps        # The nominal streaming rate, defined in Hz\n"
    "string encoding   # Stream's data format\n"
    "bool is_recommended # Is this stream recommended by RealSense SDK\n"
)
STATIC_TIME_NS = 1  # librealsense stamps device and stream descriptions at 1 ns
FIRST_FRAME_TIME_NS = 1_000_000  # frames start shortly after the descriptions
DEPTH_UNITS_DESCRIPTION = "Number of meters represented by a single depth unit"
SENSOR_NAMES = {0: DEPTH_SENSOR_NAME, 1: COLOR_SENSOR_NAME, 2: "Motion Module"}


@functools.cache  # its serializers are generated code, compiled on first use: once per process, not per file
def _typestore() -> Any:
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(STREAM_INFO_MSGDEF, "realsense_msgs/msg/StreamInfo"))
    return store


def _roslz4(data: bytes) -> bytes:
    # roslz4 accepts only independent blocks with a content checksum and no stored size,
    # the frame descriptor librealsense itself writes (FLG 0x64, BD 0x60)
    return lz4.frame.compress(
        data, block_size=lz4.frame.BLOCKSIZE_MAX1MB, block_linked=False, content_checksum=True, store_size=False
    )


class _BagMessages:
    """Builds the messages of one recording; each ``put`` creates its connection on first use."""

    def __init__(self, writer: Writer, store: Any) -> None:
        self.writer, self.store, self.types = writer, store, store.types
        self.connections: dict[str, Any] = {}

    def put(self, topic: str, msgtype: str, time_ns: int, **fields: Any) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        message = self.types[msgtype](**fields)
        self.writer.write(self.connections[topic], time_ns, self.store.serialize_ros1(message, msgtype))

    def key_value(self, topic: str, time_ns: int, key: str, value: str) -> None:
        self.put(topic, "diagnostic_msgs/msg/KeyValue", time_ns, key=key, value=value)

    def header(self, seq: int, stamp_ns: int) -> Any:
        stamp = self.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        return self.types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id="0")


def _camera_info_fields(messages: _BagMessages, intrinsics: Intrinsics) -> dict[str, Any]:
    region = messages.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return {
        "header": messages.header(0, 0),
        "height": intrinsics.height,
        "width": intrinsics.width,
        "distortion_model": DISTORTION_NAMES[intrinsics.model],
        "D": np.asarray(intrinsics.coeffs, dtype=np.float64),
        "K": intrinsics.K.ravel(),
        "R": np.zeros(9),
        "P": np.zeros(12),
        "binning_x": 0,
        "binning_y": 0,
        "roi": region,
    }


def _transform_fields(messages: _BagMessages, matrix: np.ndarray) -> dict[str, Any]:
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    translation = messages.types["geometry_msgs/msg/Vector3"](*map(float, matrix[:3, 3]))
    rotation = messages.types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w))
    return {"translation": translation, "rotation": rotation}


def _write_device(messages: _BagMessages, recording: Recording) -> None:
    device = recording.device
    messages.put("/file_version", "std_msgs/msg/UInt32", STATIC_TIME_NS, data=BAG_FILE_VERSION)
    info = [
        ("Name", device.name),
        ("Serial Number", device.serial),
        ("Firmware Version", device.firmware),
        ("Recommended Firmware Version", device.firmware),
        ("Physical Port", f"/sys/devices/virtual/booth/{device.serial}"),
        ("Debug Op Code", "15"),
        ("Advanced Mode", "YES"),
        ("Product Id", device.product_id),
        ("Usb Type Descriptor", device.usb_type),
    ]
    for key, value in info:
        messages.key_value("/device_0/info", STATIC_TIME_NS, key, value)


def _write_stream_description(messages: _BagMessages, stream: VideoStream) -> None:
    # the extrinsic is a static description, as in real files: written with the frames, a stream's
    # first frame is lost when it is the file's first frame and the stream is played on its own
    messages.put(
        f"{stream.topic}/tf/0",
        "geometry_msgs/msg/Transform",
        STATIC_TIME_NS,
        **_transform_fields(messages, stream.depth_to_stream),
    )
    messages.put(
        f"{stream.topic}/info",
        "realsense_msgs/msg/StreamInfo",
        STATIC_TIME_NS,
        fps=stream.frames.fps,
        encoding=stream.encoding,
        is_recommended=True,
    )
    messages.put(
        f"{stream.topic}/info/camera_info",
        "sensor_msgs/msg/CameraInfo",
        STATIC_TIME_NS,
        **_camera_info_fields(messages, stream.intrinsics),
    )


def _write_option(messages: _BagMessages, sensor: str, name: str, value: float, description: str) -> None:
    base = f"/device_0/{sensor}/option/{name}"
    messages.put(f"{base}/value", "std_msgs/msg/Float32", STATIC_TIME_NS, data=value)
    messages.put(f"{base}/description", "std_msgs/msg/String", STATIC_TIME_NS, data=description)


@dataclass(frozen=True, slots=True, eq=False)
class VideoStream:
    """One image stream of a bag: where it sits (``sensor_<k>/<Name>_<index>``), its encoding and frames.

    ``depth_to_stream`` (4, 4) is the stream's extrinsic from the depth stream, written as its ``tf/0``.
    """

    sensor: int
    name: str
    encoding: str
    frames: StreamFrames
    intrinsics: Intrinsics
    depth_to_stream: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def topic(self) -> str:
        return f"/device_0/sensor_{self.sensor}/{self.name}"


def _streams(recording: Recording) -> list[VideoStream]:
    streams = [VideoStream(0, "Depth_0", "mono16", recording.depth, recording.depth_intrinsics)]
    if recording.color is not None and recording.color_intrinsics is not None:
        streams.append(
            VideoStream(1, "Color_0", "rgb8", recording.color, recording.color_intrinsics, recording.color_from_depth)
        )
    return streams


def _write_frames(messages: _BagMessages, streams: Sequence[VideoStream]) -> None:
    events = sorted(
        (
            (stamp, order, stream, number, image)
            for order, stream in enumerate(streams)
            for image, stamp, number in zip(
                stream.frames.images, stream.frames.timestamps_ms, stream.frames.frame_numbers, strict=True
            )
        ),
        key=lambda event: (event[0], event[1]),
    )
    first_stamp_ms = events[0][0] if events else 0.0
    for stamp_ms, _, stream, number, image in events:
        time_ns = FIRST_FRAME_TIME_NS + round((stamp_ms - first_stamp_ms) * 1e6)
        _write_image(messages, stream, time_ns, stamp_ms, number, image)


def _write_image(
    messages: _BagMessages, stream: VideoStream, time_ns: int, stamp_ms: float, number: int, image: np.ndarray
) -> None:
    pixels = np.ascontiguousarray(image)
    messages.put(
        f"{stream.topic}/image/data",
        "sensor_msgs/msg/Image",
        time_ns,
        header=messages.header(number, round(stamp_ms * 1e6)),
        height=pixels.shape[0],
        width=pixels.shape[1],
        encoding=stream.encoding,
        is_bigendian=0,
        step=pixels.strides[0],
        data=pixels.view(np.uint8).ravel(),
    )
    metadata = [
        ("timestamp_domain", TIMESTAMP_DOMAIN_NAMES[stream.frames.timestamp_domain]),
        ("Frame Counter", str(number)),
        ("Frame Timestamp", str(round(stamp_ms * 1000))),  # microseconds, as the firmware reports it
    ]
    for key, value in metadata:
        messages.key_value(f"{stream.topic}/image/metadata", time_ns, key, value)


def write_bag(path: Path, recording: Recording, extra_streams: Sequence[VideoStream] = ()) -> None:
    """Write ``recording`` to a new ROS1 bag at ``path`` (lz4 chunks, as librealsense writes them).

    ``extra_streams`` adds further image streams (e.g. infrared on sensor 0) as real recordings may
    carry. A short burst gets lead frames so ``rs.pipeline`` playback shows it (``cameras.container``).
    Refuses to overwrite an existing file.
    """
    if path.exists():
        raise RecordingError(f"{path}: already exists; refusing to overwrite")
    streams = [*_streams(recording), *extra_streams]
    lead = lead_frames_for(max(len(stream.frames.images) for stream in streams))
    streams = [dataclasses.replace(stream, frames=with_lead_frames(stream.frames, lead)) for stream in streams]
    writer = Writer(path)
    writer.set_compression(Writer.CompressionFormat.LZ4)
    try:
        writer.open()
        writer.compressor = _roslz4  # rosbags' default lz4 frames are rejected by librealsense's roslz4
        messages = _BagMessages(writer, _typestore())
        _write_device(messages, recording)
        for sensor in sorted({stream.sensor for stream in streams}):
            name = SENSOR_NAMES.get(sensor, f"Sensor {sensor}")
            messages.key_value(f"/device_0/sensor_{sensor}/info", STATIC_TIME_NS, "Name", name)
        for stream in streams:
            _write_stream_description(messages, stream)
        _write_option(messages, "sensor_0", "Depth Units", recording.depth_scale, DEPTH_UNITS_DESCRIPTION)
        if lead:
            messages.put(LEAD_FRAMES_TOPIC, "std_msgs/msg/UInt32", STATIC_TIME_NS, data=lead)
        _write_frames(messages, streams)
        writer.close()
    except BaseException:
        writer.abort()  # close the file even when writing it failed (a full disk): its caller removes it
        raise
