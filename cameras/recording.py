"""The in-memory form of one camera's recording (one ``.bag`` or ``.db3`` file)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.rgbd import RGBDFrame


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What a RealSense device reports about itself (``rs2_camera_info``)."""

    serial: str
    name: str = "Intel RealSense D415"
    firmware: str = "05.16.00.01"
    product_id: str = "0AD3"
    usb_type: str = "3.2"


@dataclass(frozen=True, slots=True)
class StreamFrames:
    """The frames of one stream: images with their device timestamps (ms) and frame numbers."""

    images: tuple[np.ndarray, ...]
    timestamps_ms: tuple[float, ...]
    frame_numbers: tuple[int, ...]
    fps: int = 30
    timestamp_domain: str = "hardware_clock"

    def __post_init__(self) -> None:
        if not len(self.images) == len(self.timestamps_ms) == len(self.frame_numbers):
            raise ValueError("stream frames: images, timestamps and frame numbers differ in count")


@dataclass(frozen=True, slots=True, eq=False)
class SensorCalibration:
    """What a camera's recording says about its sensors, as reconstruction software needs it:
    depth and colour intrinsics (colour None without a colour stream), ``color_from_depth`` (4, 4)
    mapping depth-sensor points to colour-sensor points (metres), and the depth units (metres per
    z16 unit)."""

    depth_intrinsics: Intrinsics
    color_intrinsics: Intrinsics | None
    color_from_depth: np.ndarray
    depth_units_m: float


@dataclass(frozen=True, slots=True, eq=False)
class Recording:
    """One camera's recording: device info, depth (z16) and colour (rgb8) streams and calibration.

    ``color_from_depth`` (4, 4) maps points in the depth sensor's frame to the colour sensor's frame.
    ``color`` and ``color_intrinsics`` are None when the recording has no colour stream.
    """

    device: DeviceInfo
    depth_scale: float
    depth_intrinsics: Intrinsics
    depth: StreamFrames
    color_intrinsics: Intrinsics | None
    color: StreamFrames | None
    color_from_depth: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def serial(self) -> str:
        return self.device.serial

    @property
    def sensors(self) -> SensorCalibration:
        """The recording's intrinsics, depth-to-colour extrinsic and depth units."""
        return SensorCalibration(self.depth_intrinsics, self.color_intrinsics, self.color_from_depth, self.depth_scale)

    def frames(self) -> list[RGBDFrame]:
        """Pair every depth frame with the colour frame nearest in time."""
        paired = []
        for image, stamp, number in zip(
            self.depth.images, self.depth.timestamps_ms, self.depth.frame_numbers, strict=True
        ):
            color_rgb, color_stamp, color_number = None, 0.0, 0
            if self.color is not None and self.color.images:
                nearest = int(np.argmin(np.abs(np.asarray(self.color.timestamps_ms) - stamp)))
                color_rgb = self.color.images[nearest]
                color_stamp, color_number = self.color.timestamps_ms[nearest], self.color.frame_numbers[nearest]
            paired.append(
                RGBDFrame(
                    serial=self.serial,
                    depth_raw=image,
                    depth_scale=self.depth_scale,
                    depth_intrinsics=self.depth_intrinsics,
                    color_rgb=color_rgb,
                    color_intrinsics=self.color_intrinsics,
                    color_from_depth=self.color_from_depth,
                    depth_timestamp_ms=stamp,
                    color_timestamp_ms=color_stamp,
                    depth_frame_number=number,
                    color_frame_number=color_number,
                )
            )
        return paired


def _float32(value: float) -> float:
    return float(np.float32(value))


def _stored_intrinsics(intrinsics: Intrinsics) -> Intrinsics:
    coeffs = tuple(_float32(c) for c in intrinsics.coeffs)
    return replace(intrinsics, fx=_float32(intrinsics.fx), fy=_float32(intrinsics.fy), ppx=_float32(intrinsics.ppx),
                   ppy=_float32(intrinsics.ppy), coeffs=coeffs)  # type: ignore[arg-type]


def as_stored(recording: Recording) -> Recording:
    """The recording with its calibration as a ``.bag`` / ``.db3`` holds it: librealsense keeps depth
    scale, intrinsics and extrinsics as float32. A capture extracts features from this form, so what
    it keeps matches what reading the file back gives (a live camera's values are float32 already)."""
    color = recording.color_intrinsics
    return replace(
        recording,
        depth_scale=_float32(recording.depth_scale),
        depth_intrinsics=_stored_intrinsics(recording.depth_intrinsics),
        color_intrinsics=_stored_intrinsics(color) if color is not None else None,
        color_from_depth=recording.color_from_depth.astype(np.float32).astype(np.float64),
    )
