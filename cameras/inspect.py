"""``booth inspect``: what a RealSense recording holds, as librealsense plays it.

Device, streams, intrinsics, depth units and extrinsics come from pyrealsense2's playback; each
stream is played once, one at a time, to count its frames and read its timestamp span. Only the
file-format version is read from the container itself (ROS1 bag or ROS2 sqlite), since the SDK
does not expose it.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera_model import Intrinsics
from cameras.container import container_facts
from cameras.errors import RecordingError
from cameras.playback import (
    RECORDING_SUFFIXES,
    device_info,
    enum_name,
    extrinsic,
    intrinsics_of,
    load_playback_device,
    play_stream,
    rs_module,
)
from cameras.recording import DeviceInfo


@dataclass(frozen=True, slots=True)
class StreamSummary:
    """One recorded stream: its kind (Depth, Color, Infrared, Accel, ...), format, size, rate and frames."""

    kind: str
    index: int
    sensor: str
    format: str
    width: int | None
    height: int | None
    fps: int
    intrinsics: Intrinsics | None
    frame_count: int
    timestamp_domain: str | None
    first_timestamp_ms: float | None
    last_timestamp_ms: float | None

    @property
    def span_s(self) -> float:
        if self.first_timestamp_ms is None or self.last_timestamp_ms is None:
            return 0.0
        return (self.last_timestamp_ms - self.first_timestamp_ms) / 1000


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """Everything ``booth inspect`` reports about one recording file."""

    path: Path
    container: str
    file_version: int | None
    device: DeviceInfo
    streams: tuple[StreamSummary, ...]
    depth_units_m: float | None
    depth_to_color: np.ndarray | None
    lead_frames: int = 0  # copies of the first frame before the burst, counted in the streams' frames

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable form (metres, milliseconds, row-major 4x4)."""
        return {
            "path": str(self.path),
            "container": self.container,
            "file_version": self.file_version,
            "lead_frames": self.lead_frames,
            "device": asdict(self.device),
            "depth_units_m": self.depth_units_m,
            "depth_to_color": None if self.depth_to_color is None else self.depth_to_color.tolist(),
            "streams": [
                {
                    **asdict(s),
                    "intrinsics": None if s.intrinsics is None else _intrinsics_dict(s.intrinsics),
                    "span_s": s.span_s,
                }
                for s in self.streams
            ],
        }


def _intrinsics_dict(intrinsics: Intrinsics) -> dict[str, Any]:
    return {**asdict(intrinsics), "model": intrinsics.model.value, "coeffs": list(intrinsics.coeffs)}


def _stream_summary(rs: Any, path: Path, playback: Any, sensor: Any, profile: Any) -> StreamSummary:
    frames = play_stream(rs, path, playback, sensor, profile, keep_images=False, expected=None)
    video = profile.is_video_stream_profile()
    size = profile.as_video_stream_profile() if video else None
    stamps = frames.timestamps_ms
    return StreamSummary(
        kind=enum_name(profile.stream_type()).capitalize(),
        index=int(profile.stream_index()),
        sensor=sensor.get_info(rs.camera_info.name) if sensor.supports(rs.camera_info.name) else "",
        format=enum_name(profile.format()),
        width=size.width() if size else None,
        height=size.height() if size else None,
        fps=int(profile.fps()),
        intrinsics=intrinsics_of(profile) if video else None,
        frame_count=len(stamps),
        timestamp_domain=frames.timestamp_domain if stamps else None,
        first_timestamp_ms=min(stamps) if stamps else None,
        last_timestamp_ms=max(stamps) if stamps else None,
    )


def inspect_recording(path: Path) -> RecordingSummary:
    """Summarise a ``.bag`` or ``.db3`` recording; raises RecordingError naming the file if unreadable."""
    path = Path(path)
    if not path.is_file() or path.suffix not in RECORDING_SUFFIXES:
        raise RecordingError(f"{path}: no such .bag or .db3 recording")
    facts = container_facts(path)
    rs = rs_module()
    device, playback = load_playback_device(rs, path)
    pairs = [(sensor, profile) for sensor in device.query_sensors() for profile in sensor.get_stream_profiles()]
    streams = tuple(_stream_summary(rs, path, playback, sensor, profile) for sensor, profile in pairs)
    depth = next(((s, p) for s, p in pairs if p.stream_type() == rs.stream.depth), None)
    color = next((p for _, p in pairs if p.stream_type() == rs.stream.color), None)
    return RecordingSummary(
        path=path,
        container="ROS1 bag" if path.suffix == ".bag" else "ROS2 sqlite (db3)",
        file_version=facts.file_version,
        lead_frames=facts.lead_frames,
        device=device_info(rs, device),
        streams=streams,
        depth_units_m=float(depth[0].as_depth_sensor().get_depth_scale()) if depth else None,
        depth_to_color=extrinsic(depth[1], color) if depth and color else None,
    )


def format_summary(summary: RecordingSummary) -> str:
    """The human-readable report of ``booth inspect``."""
    device = summary.device
    lines = [
        f"{summary.path}",
        f"  container      {summary.container}, file version {summary.file_version}"
        + (f", {summary.lead_frames} lead frames before the burst (for rs.pipeline playback)"
           if summary.lead_frames else ""),
        f"  device         {device.name}, serial {device.serial}, firmware {device.firmware}",
        f"                 product id {device.product_id or '-'}, USB {device.usb_type or '-'}",
    ]
    if summary.depth_units_m is not None:
        lines.append(f"  depth units    {summary.depth_units_m:.6g} m")
    for stream in summary.streams:
        size = f"{stream.width}x{stream.height}" if stream.width else "-"
        lines.append(
            f"  stream         {stream.kind} {stream.index} ({stream.sensor}): {stream.format} {size} "
            f"@ {stream.fps} fps, {stream.frame_count} frames over {stream.span_s:.3f} s, "
            f"timestamps {stream.timestamp_domain or '-'}"
        )
        if stream.intrinsics is not None:
            i = stream.intrinsics
            coeffs = ", ".join(f"{c:.6g}" for c in i.coeffs)
            lines.append(
                f"                 fx {i.fx:.3f} fy {i.fy:.3f} ppx {i.ppx:.3f} ppy {i.ppy:.3f}, "
                f"{i.model.value} [{coeffs}]"
            )
    if summary.depth_to_color is not None:
        t_mm = summary.depth_to_color[:3, 3] * 1000
        lines.append(
            f"  depth->colour  translation [{t_mm[0]:.2f}, {t_mm[1]:.2f}, {t_mm[2]:.2f}] mm "
            f"({np.linalg.norm(t_mm):.2f} mm), rotation {_angle_deg(summary.depth_to_color):.3f} deg"
        )
    return "\n".join(lines)


def _angle_deg(matrix: np.ndarray) -> float:
    cos = np.clip((np.trace(matrix[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def inspect_isolated(path: Path) -> RecordingSummary:
    """``inspect_recording`` in a worker process, so a librealsense crash on a bad file is an error, not a crash."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        try:
            return pool.submit(inspect_recording, Path(path)).result()
        except BrokenProcessPool as error:
            raise RecordingError(f"{path}: librealsense crashed while reading this file") from error
