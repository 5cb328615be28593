"""Write a Recording as a ``.db3`` file with librealsense's own recorder (SDK 2.59).

The SDK's software device plays the role of the camera and ``rs.recorder`` writes what a real
device would, so the file is exactly what SDK 2.59 produces. pyrealsense2 is imported here only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera_model import Distortion, Intrinsics
from cameras.container import LEAD_FRAMES_TOPIC, cdr_uint32, lead_frames_for, with_lead_frames
from cameras.errors import RecordingError
from cameras.realsense_layout import COLOR_SENSOR_NAME, DEPTH_SENSOR_NAME
from cameras.recording import Recording, StreamFrames

DEPTH_BYTES_PER_PIXEL = 2
COLOR_BYTES_PER_PIXEL = 3


def _rs() -> Any:
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK stays out of modules that don't need it

    return rs


def _rs_intrinsics(rs: Any, intrinsics: Intrinsics) -> Any:
    result = rs.intrinsics()
    result.width, result.height = intrinsics.width, intrinsics.height
    result.fx, result.fy, result.ppx, result.ppy = intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    result.model = getattr(rs.distortion, intrinsics.model.value if intrinsics.model is not Distortion.NONE else "none")
    result.coeffs = list(intrinsics.coeffs)
    return result


def _add_stream(
    rs: Any,
    sensor: Any,
    kind: Any,
    uid: int,
    frames: StreamFrames,
    intrinsics: Intrinsics,
    fmt: Any,
    bytes_per_pixel: int,
) -> Any:
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps = intrinsics.width, intrinsics.height, frames.fps
    stream.bpp, stream.fmt = bytes_per_pixel, fmt
    stream.intrinsics = _rs_intrinsics(rs, intrinsics)
    return sensor.add_video_stream(stream)


def _push(
    rs: Any,
    sensor: Any,
    profile: Any,
    frames: StreamFrames,
    index: int,
    bytes_per_pixel: int,
    depth_scale: float | None,
    keep_alive: list[np.ndarray],
) -> None:
    pixels = np.ascontiguousarray(frames.images[index])
    keep_alive.append(pixels)  # the SDK reads the buffer after on_video_frame returns
    frame = rs.software_video_frame()
    frame.pixels, frame.bpp, frame.stride = pixels, bytes_per_pixel, pixels.shape[1] * bytes_per_pixel
    frame.timestamp, frame.frame_number = frames.timestamps_ms[index], frames.frame_numbers[index]
    frame.domain = getattr(rs.timestamp_domain, frames.timestamp_domain)
    frame.profile = profile.as_video_stream_profile()
    if depth_scale is not None:
        frame.depth_units = depth_scale
    sensor.on_video_frame(frame)


def _software_device(rs: Any, recording: Recording) -> Any:
    device = rs.software_device()
    info = recording.device
    for key, value in [
        ("name", info.name),
        ("serial_number", info.serial),
        ("firmware_version", info.firmware),
        ("recommended_firmware_version", info.firmware),
        ("product_id", info.product_id),
        ("usb_type_descriptor", info.usb_type),
    ]:
        device.register_info(getattr(rs.camera_info, key), value)
    return device


def write_db3(path: Path, recording: Recording) -> None:
    """Write ``recording`` to a new ``.db3`` at ``path`` through librealsense's recorder.

    A short burst gets lead frames so ``rs.pipeline`` playback shows it (``cameras.container``).
    Refuses to overwrite an existing file.
    """
    if path.exists():
        raise RecordingError(f"{path}: already exists; refusing to overwrite")
    lead = lead_frames_for(len(recording.depth.images))
    recording = dataclasses.replace(
        recording, depth=with_lead_frames(recording.depth, lead),
        color=with_lead_frames(recording.color, lead) if recording.color is not None else None)
    rs = _rs()
    device = _software_device(rs, recording)
    depth_sensor = device.add_sensor(DEPTH_SENSOR_NAME)
    depth_profile = _add_stream(
        rs,
        depth_sensor,
        rs.stream.depth,
        0,
        recording.depth,
        recording.depth_intrinsics,
        rs.format.z16,
        DEPTH_BYTES_PER_PIXEL,
    )
    depth_sensor.add_read_only_option(rs.option.depth_units, recording.depth_scale)
    sensors = [(depth_sensor, depth_profile, recording.depth, DEPTH_BYTES_PER_PIXEL, recording.depth_scale)]
    if recording.color is not None and recording.color_intrinsics is not None:
        color_sensor = device.add_sensor(COLOR_SENSOR_NAME)
        color_profile = _add_stream(
            rs,
            color_sensor,
            rs.stream.color,
            1,
            recording.color,
            recording.color_intrinsics,
            rs.format.rgb8,
            COLOR_BYTES_PER_PIXEL,
        )
        extrinsic = rs.extrinsics()
        extrinsic.rotation = recording.color_from_depth[:3, :3].T.ravel().tolist()  # librealsense is column-major
        extrinsic.translation = recording.color_from_depth[:3, 3].tolist()
        depth_profile.register_extrinsics_to(color_profile, extrinsic)
        sensors.append((color_sensor, color_profile, recording.color, COLOR_BYTES_PER_PIXEL, None))
    keep_alive: list[np.ndarray] = []
    try:
        recorder = rs.recorder(str(path), device)
        for sensor, profile, *_ in sensors:
            sensor.open(profile)
            sensor.start(lambda frame: None)
        # frames in device-time order across the sensors and paced as a camera delivers them: the
        # recorder stamps each message on arrival, and rs.pipeline playback replays those stamps,
        # so frames pushed at once (or all depth, then all colour) give it no frameset
        events = sorted((frames.timestamps_ms[index], order, index) for order, (_, _, frames, _, _) in
                        enumerate(sensors) for index in range(len(frames.images)))
        start_s, first_ms = time.monotonic(), events[0][0] if events else 0.0
        for stamp_ms, order, index in events:
            time.sleep(max(0.0, (stamp_ms - first_ms) / 1000.0 - (time.monotonic() - start_s)))
            sensor, profile, frames, bytes_per_pixel, scale = sensors[order]
            _push(rs, sensor, profile, frames, index, bytes_per_pixel, scale, keep_alive)
        for sensor, *_ in sensors:
            sensor.stop()
            sensor.close()
        del recorder  # the recorder finalises the file when it is released
    except RuntimeError as error:
        raise RecordingError(f"{path}: librealsense recorder failed: {error}") from error
    if lead:
        _mark_lead_frames(path, lead)


def _mark_lead_frames(path: Path, lead: int) -> None:
    """Add the lead-frame count to the finished file, as a topic of its own (librealsense ignores it)."""
    try:
        with contextlib.closing(sqlite3.connect(path, isolation_level=None)) as database:
            database.execute("BEGIN IMMEDIATE")
            topic = database.execute(
                "INSERT INTO topics (name, type, serialization_format, offered_qos_profiles) VALUES (?, ?, ?, '')",
                (LEAD_FRAMES_TOPIC, "std_msgs/msg/UInt32", "cdr")).lastrowid
            database.execute("INSERT INTO messages (topic_id, timestamp, data) VALUES (?, 0, ?)",
                             (topic, cdr_uint32(lead)))
            database.execute("COMMIT")
    except sqlite3.Error as error:
        raise RecordingError(f"{path}: could not mark its {lead} lead frames: {error}") from error
