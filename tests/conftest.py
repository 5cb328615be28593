"""Shared fixtures: seeded generators, recordings made for a test, and the shared real-file folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.camera_model import Distortion, Intrinsics
from calibration.transforms import make_transform
from cameras.recording import DeviceInfo, Recording, StreamFrames

SHARED_FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "realsense"
REAL_D435_BAG = SHARED_FIXTURES / "d435_single_depth_color_640x480.bag"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261212)


@pytest.fixture
def real_d435_bag() -> Path:
    if not REAL_D435_BAG.is_file():
        pytest.skip(f"the shared real recording is absent: {REAL_D435_BAG} (it lives in ../shared/fixtures)")
    return REAL_D435_BAG


def make_recording(
    rng: np.random.Generator,
    frames: int = 2,
    depth_size: tuple[int, int] = (424, 240),
    color_size: tuple[int, int] = (320, 180),
    serial: str = "213622070101",
) -> Recording:
    """A recording with random images, distinct stream sizes, distortion models and a rotated extrinsic."""
    width, height = depth_size
    color_width, color_height = color_size
    depth_intrinsics = Intrinsics(
        width,
        height,
        305.25,
        305.5,
        width / 2 + 0.3,
        height / 2 - 0.4,
        Distortion.BROWN_CONRADY,
        (0.01, -0.02, 0.001, 0.0005, 0.003),
    )
    color_intrinsics = Intrinsics(
        color_width,
        color_height,
        230.0,
        230.5,
        color_width / 2 - 0.5,
        color_height / 2,
        Distortion.INVERSE_BROWN_CONRADY,
        (0.1, -0.2, 0.001, 0.0005, 0.05),
    )
    color_from_depth = make_transform(Rotation.from_euler("xyz", [0.3, -0.5, 1.0], degrees=True), [0.015, 3e-4, -2e-4])
    depth = StreamFrames(
        tuple(rng.integers(0, 65535, (height, width), dtype=np.uint16) for _ in range(frames)),
        tuple(1000.0 + 33.25 * i for i in range(frames)),
        tuple(range(7, 7 + frames)),
        fps=30,
    )
    color = StreamFrames(
        tuple(rng.integers(0, 255, (color_height, color_width, 3), dtype=np.uint8) for _ in range(frames)),
        tuple(1001.5 + 33.25 * i for i in range(frames)),
        tuple(range(40, 40 + frames)),
        fps=30,
    )
    return Recording(DeviceInfo(serial), 0.001, depth_intrinsics, depth, color_intrinsics, color, color_from_depth)
