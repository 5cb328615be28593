"""Write a Recording as a ``.db3`` file with librealsense's own recorder (SDK 2.59).

The SDK's software device plays the role of the camera and ``rs.recorder`` writes what a real
device would, so the file is exactly what SDK 2.59 produces. pyrealsense2 is imported here only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera_model import Distortion, Intrinsics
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
    bytes_per_pixel: int,
    depth_scale: float | None,
    keep_alive: list[np.ndarray],
) -> None:
    domain = getattr(rs.timestamp_domain, frames.timestamp_domain)
    for image, stamp_ms, number in zip(frames.images, frames.timestamps_ms, frames.frame_numbers, strict=True):
        pixels = np.ascontiguousarray(image)
        keep_alive.append(pixels)  # the SDK reads the buffer after on_video_frame returns
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = pixels, bytes_per_pixel, pixels.shape[1] * bytes_per_pixel
        frame.timestamp, frame.domain, frame.frame_number = stamp_ms, domain, number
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

    Refuses to overwrite an existing file.
    """
    if path.exists():
        raise RecordingError(f"{path}: already exists; refusing to overwrite")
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
        for sensor, profile, frames, bytes_per_pixel, scale in sensors:
            _push(rs, sensor, profile, frames, bytes_per_pixel, scale, keep_alive)
        for sensor, *_ in sensors:
            sensor.stop()
            sensor.close()
        del recorder  # the recorder finalises the file when it is released
    except RuntimeError as error:
        raise RecordingError(f"{path}: librealsense recorder failed: {error}") from error
