"""Read a RealSense recording (``.bag`` or ``.db3``) into a Recording with pyrealsense2's playback.

Each stream is played on its own from the start of the file (sensor-level ``open``, then pause,
``seek(0)``, ``start`` into a frame queue, resume): on these machines that is lossless, where ``rs.pipeline``
playback drops leading framesets and starting both sensors together loses frames. Playback can
crash the process on rare files, so ``read_recordings`` reads in worker processes and retries once.
"""

from __future__ import annotations

import dataclasses
import faulthandler
import multiprocessing
import time
from collections.abc import Iterable, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.camera_model import Distortion, Intrinsics
from cameras.container import container_facts
from cameras.errors import RecordingError
from cameras.isolation import map_isolated
from cameras.recording import DeviceInfo, Recording, StreamFrames

RECORDING_SUFFIXES = (".bag", ".db3")
POLL_TIMEOUT_MS = 10  # short waits: non-real-time playback delivers frames as fast as we take them
RESTART_GRACE_S = 1.0  # after seek(0) the playback may still report "stopped" until it restarts
STREAM_TIMEOUT_S = 30.0  # a stream that has not ended by then is reported, not waited on forever
PLAYBACK_ATTEMPTS = 4  # a stream that comes up short of the container's count is replayed
QUEUE_CAPACITY = 4096  # frames per stream held before we copy them out; recordings are short bursts
LOAD_TIMEOUT_S = 30.0  # opening a recording takes well under a second; a worker stuck this long is ended

_COLOR_CONVERSIONS = {
    "rgb8": None,
    "bgr8": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "yuyv": cv2.COLOR_YUV2RGB_YUYV,
    "uyvy": cv2.COLOR_YUV2RGB_UYVY,
}


def rs_module() -> Any:
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK stays out of modules that don't need it

    return rs


def enum_name(value: Any) -> str:
    """``rs.format.z16`` -> ``"z16"``."""
    return str(value).rsplit(".", 1)[-1]


def intrinsics_of(profile: Any) -> Intrinsics:
    """A video stream profile's intrinsics."""
    raw = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(
        width=raw.width,
        height=raw.height,
        fx=raw.fx,
        fy=raw.fy,
        ppx=raw.ppx,
        ppy=raw.ppy,
        model=Distortion(enum_name(raw.model)),
        coeffs=tuple(float(c) for c in raw.coeffs),  # type: ignore[arg-type]
    )


def extrinsic(source: Any, target: Any) -> np.ndarray:
    """``target_from_source`` (4, 4) between two stream profiles, metres."""
    raw = source.get_extrinsics_to(target)
    matrix = np.eye(4)
    matrix[:3, :3] = np.asarray(raw.rotation, dtype=np.float64).reshape(3, 3).T  # librealsense is column-major
    matrix[:3, 3] = raw.translation
    return matrix


def device_info(rs: Any, device: Any) -> DeviceInfo:
    """What the (playback) device reports about itself."""

    def info(key: str, default: str) -> str:
        field = getattr(rs.camera_info, key)
        return device.get_info(field) if device.supports(field) else default

    return DeviceInfo(
        serial=info("serial_number", ""),
        name=info("name", "unknown"),
        firmware=info("firmware_version", ""),
        product_id=info("product_id", ""),
        usb_type=info("usb_type_descriptor", ""),
    )


def _image(frame: Any, format_name: str) -> np.ndarray:
    pixels = np.asanyarray(frame.get_data()).copy()
    if format_name == "z16":
        return pixels
    conversion = _COLOR_CONVERSIONS[format_name]
    return pixels if conversion is None else cv2.cvtColor(pixels, conversion)


def _play_once(
    rs: Any,
    path: Path,
    playback: Any,
    sensor: Any,
    profile: Any,
    keep_images: bool,
    frames: dict[tuple[int, float], np.ndarray | None],
) -> str:
    format_name = enum_name(profile.format())
    queue = rs.frame_queue(QUEUE_CAPACITY, keep_frames=True)
    sensor.open(profile)
    sensor.start(queue)
    # rewinding after start is the order that lost no frame in our trials; it may deliver one
    # twice, so frames are keyed by (frame number, timestamp)
    playback.seek(timedelta(0))
    domain, started = "hardware_clock", time.monotonic()
    try:
        while True:
            received, frame = queue.try_wait_for_frame(POLL_TIMEOUT_MS)
            if received:
                key = (int(frame.get_frame_number()), float(frame.get_timestamp()))
                if key not in frames:
                    frames[key] = _image(frame, format_name) if keep_images else None
                domain = enum_name(frame.get_frame_timestamp_domain())
            elif playback.current_status() == rs.playback_status.stopped and (
                frames or time.monotonic() > started + RESTART_GRACE_S
            ):
                return domain
            elif time.monotonic() > started + STREAM_TIMEOUT_S:
                raise RecordingError(f"{path}: {profile.stream_name()} stream did not end within {STREAM_TIMEOUT_S} s")
    finally:
        sensor.stop()
        sensor.close()


def stream_key(profile: Any) -> str:
    """The container's name of a stream (``"Depth_0"``, ``"Color_0"``, ``"Infrared_1"``)."""
    return f"{enum_name(profile.stream_type()).capitalize()}_{profile.stream_index()}"


def play_stream(
    rs: Any, path: Path, playback: Any, sensor: Any, profile: Any, keep_images: bool = True, expected: int | None = None
) -> StreamFrames:
    """Play one stream of a loaded recording from its start; images are kept only if ``keep_images``.

    With ``expected`` (the container's frame count) a playback that delivered fewer frames is
    repeated, and a stream still short after ``PLAYBACK_ATTEMPTS`` raises RecordingError.
    """
    frames: dict[tuple[int, float], np.ndarray | None] = {}
    domain = "hardware_clock"
    for _attempt in range(PLAYBACK_ATTEMPTS if expected else 1):
        domain = _play_once(rs, path, playback, sensor, profile, keep_images, frames)
        if expected is None or len(frames) >= expected:
            break
    if expected is not None and len(frames) < expected:
        raise RecordingError(
            f"{path}: librealsense delivered {len(frames)} of the {expected} {profile.stream_name()} frames"
        )
    ordered = sorted(frames.items(), key=lambda item: (item[0][1], item[0][0]))
    images = tuple(image if image is not None else np.empty(0) for _, image in ordered)
    return StreamFrames(
        images,
        tuple(stamp for (_, stamp), _ in ordered),
        tuple(number for (number, _), _ in ordered),
        fps=int(profile.fps()),
        timestamp_domain=domain,
    )


def burst_of(path: Path, frames: StreamFrames, lead_frames: int) -> StreamFrames:
    """A stream without the lead frames our writers put before the burst (``cameras.container``)."""
    if lead_frames == 0:
        return frames
    if lead_frames >= len(frames.images):
        raise RecordingError(f"{path}: the file says {lead_frames} lead frames, but a stream holds only "
                             f"{len(frames.images)} frames")
    return dataclasses.replace(frames, images=frames.images[lead_frames:],
                               timestamps_ms=frames.timestamps_ms[lead_frames:],
                               frame_numbers=frames.frame_numbers[lead_frames:])


def load_playback_device(rs: Any, path: Path) -> tuple[Any, Any]:
    """Open a recording as a librealsense playback device in non-real-time mode.

    librealsense spins forever opening some damaged files (tests/reliability) and the call cannot be
    interrupted, so in a worker process a file not opened within ``LOAD_TIMEOUT_S`` ends the process:
    the isolation layer reports it like a crash, naming the file. The caller's process is never ended.
    """
    in_worker = multiprocessing.parent_process() is not None
    if in_worker:
        faulthandler.dump_traceback_later(LOAD_TIMEOUT_S, exit=True)
    try:
        device = rs.context().load_device(str(path))
    except RuntimeError as error:
        raise RecordingError(f"{path}: cannot be opened by librealsense: {error}") from error
    finally:
        if in_worker:
            faulthandler.cancel_dump_traceback_later()
    playback = device.as_playback()
    playback.set_real_time(False)
    return device, playback


def _find_profile(sensors: Sequence[Any], stream: Any, formats: Iterable[str]) -> tuple[Any, Any] | None:
    allowed = set(formats)
    for sensor in sensors:
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == stream and enum_name(profile.format()) in allowed:
                return sensor, profile
    return None


def read_recording(path: Path) -> Recording:
    """Read one recording in this process: depth (z16) and colour streams, intrinsics, extrinsic, serial.

    Other streams (infrared, motion) are ignored. Raises RecordingError naming the file when it
    is missing, unreadable or has no depth stream.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    if path.suffix not in RECORDING_SUFFIXES:
        raise RecordingError(f"{path}: not a RealSense recording (expected {' or '.join(RECORDING_SUFFIXES)})")
    facts = container_facts(path)  # first: a container rosbags or sqlite refuses never reaches librealsense
    counts = facts.frame_counts
    rs = rs_module()
    device, playback = load_playback_device(rs, path)
    # librealsense raises RuntimeError on what a damaged file lacks (e.g. "Requested extrinsics are not
    # available!", found by tests/reliability); ValueError and cv2.error come of what it says (a
    # distortion model we do not know, frames whose size is not their profile's)
    try:
        sensors = list(device.query_sensors())
        depth = _find_profile(sensors, rs.stream.depth, ["z16"])
        if depth is None:
            raise RecordingError(f"{path}: has no z16 depth stream")
        color = _find_profile(sensors, rs.stream.color, _COLOR_CONVERSIONS)
        played = play_stream(rs, path, playback, *depth, expected=counts.get(stream_key(depth[1])))
        depth_frames = burst_of(path, played, facts.lead_frames)
        color_frames = None
        if color:
            played = play_stream(rs, path, playback, *color, expected=counts.get(stream_key(color[1])))
            color_frames = burst_of(path, played, facts.lead_frames)
        return Recording(
            device=device_info(rs, device),
            depth_scale=float(depth[0].as_depth_sensor().get_depth_scale()),
            depth_intrinsics=intrinsics_of(depth[1]),
            depth=depth_frames,
            color_intrinsics=intrinsics_of(color[1]) if color else None,
            color=color_frames,
            color_from_depth=extrinsic(depth[1], color[1]) if color else np.eye(4),
        )
    except (RuntimeError, ValueError, cv2.error) as error:
        raise RecordingError(f"{path}: playback failed: {error}") from error


def _read_or_error(path: Path) -> Recording | RecordingError:
    try:
        return read_recording(path)
    except RecordingError as error:
        return error


def read_recordings(paths: Sequence[Path], workers: int = 2) -> dict[Path, Recording | RecordingError]:
    """Read many recordings in ``workers`` processes; each path maps to its Recording or its error.

    A process crash inside librealsense costs only a retry of the files that were in flight.
    """
    paths = [Path(p) for p in paths]
    results = map_isolated(_read_or_error, [(path,) for path in paths], workers)
    return {
        path: result if isinstance(result, Recording | RecordingError) else RecordingError(f"{path}: {result}")
        for path, result in zip(paths, results, strict=True)
    }
