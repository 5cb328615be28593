"""What the operator page's result view shows besides the document: point-to-model distance
histograms per camera and the merged cloud, as JSON.

Both are computed once, in the job process at calibration time (``calibration.model_residuals``),
checked against their response models and handed to the publisher in the version's report under
``residuals`` and ``cloud``; it stores them in files of their own in the same atomic step as the
version (``Publisher.view``), so they never change and are served as stored. A version stored
before they existed (or by a nightly recalibration, whose report has no observations of its own
to show) has neither: asking for them is a 404 that says so.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.model_residuals import (
    MergedCloud,
    ResidualHistograms,
    camera_models,
    merge_cloud,
    model_residuals,
    used_observations,
)
from calibration.observation import CubeObservation
from calibration.result import CalibrationResult
from service.exports import PALETTE
from service.publishing import CLOUD_VIEW, RESIDUALS_VIEW
from service.schemas import CloudOut, ResidualsOut

M_TO_MM = 1000.0
MM_DECIMALS = 3  # distances in mm to 1 um: far below any depth noise
POSITION_DECIMALS = 4  # cloud coordinates in metres to 0.1 mm
RGB_MAX = 255


def residuals_payload(histograms: ResidualHistograms) -> dict[str, Any]:
    """The ``GET /api/calibrations/{v}/residuals`` body (``schemas.ResidualsOut``), millimetres."""
    return {
        "bin_edges_mm": _mm(histograms.bin_edges_m),
        "cameras": [
            {"serial": c.serial, "row": c.row, "col": c.col, "counts": [int(n) for n in c.counts],
             "median_mm": round(c.median_m * M_TO_MM, MM_DECIMALS), "p95_mm": round(c.p95_m * M_TO_MM, MM_DECIMALS),
             "points": c.points, "observations": c.observations}
            for c in histograms.cameras
        ],
    }


def camera_colours(count: int) -> np.ndarray:
    """RGB 0-255 (count, 3) of cameras 0..count-1: the PLY export's palette, cycled."""
    return np.rint(PALETTE[np.arange(count) % len(PALETTE)] * RGB_MAX).astype(int)


def cloud_payload(cloud: MergedCloud) -> dict[str, Any]:
    """The ``GET /api/calibrations/{v}/cloud`` body (``schemas.CloudOut``): nested ``[x, y, z]``
    metres in the reference frame and ``[r, g, b]`` 0-255 per point, one colour per camera."""
    colours = camera_colours(len(cloud.serials))
    return {
        "frame": "reference",
        "units": "metres",
        "positions": np.round(cloud.points_reference, POSITION_DECIMALS).tolist(),
        "colours": colours[cloud.owners].tolist(),
        "cameras": [{"serial": serial, "colour": colour} for serial, colour in zip(cloud.serials, colours.tolist(),
                                                                                   strict=True)],
    }


def cloud_sources(observations: Iterable[CubeObservation], result: CalibrationResult
                  ) -> list[tuple[str, np.ndarray]]:
    """``(serial, points_camera)`` of the cube face points the calibration used (scene points may follow)."""
    return [(o.serial, o.points) for o in used_observations(observations, result)]


def calibration_views(observations: Iterable[CubeObservation], result: CalibrationResult,
                      intrinsics: Mapping[str, Intrinsics]) -> dict[str, Any]:
    """Both views of one calibration, keyed as the report carries them, checked against their
    response models (they are served as stored)."""
    observations = list(observations)
    histograms = model_residuals(observations, result, intrinsics)
    cloud = merge_cloud(cloud_sources(observations, result), camera_models(result, intrinsics))
    return {RESIDUALS_VIEW: ResidualsOut.model_validate(residuals_payload(histograms)).model_dump(mode="json"),
            CLOUD_VIEW: CloudOut.model_validate(cloud_payload(cloud)).model_dump(mode="json")}


def _mm(values_m: np.ndarray) -> list[float]:
    return [round(float(v) * M_TO_MM, MM_DECIMALS) for v in values_m]
