"""``booth inspect`` reports what a recording holds; the real D435 file exactly as its README says."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cameras.bag_writer import write_bag
from cameras.db3_writer import write_db3
from cameras.inspect import inspect_recording
from service.cli import main
from tests.conftest import make_recording


def test_real_d435_file_is_reported_as_its_readme_describes(real_d435_bag: Path) -> None:
    summary = inspect_recording(real_d435_bag)

    assert (summary.device.name, summary.device.serial, summary.device.firmware) == (
        "Intel RealSense D435",
        "728612070259",
        "05.09.14.00",
    )
    assert summary.file_version == 3
    assert summary.depth_units_m == pytest.approx(0.001)
    depth, color = summary.streams
    assert (depth.kind, depth.format, depth.width, depth.height, depth.fps, depth.frame_count) == (
        "Depth",
        "z16",
        640,
        480,
        6,
        2,
    )
    assert (color.kind, color.format, color.width, color.height, color.fps, color.frame_count) == (
        "Color",
        "rgb8",
        640,
        480,
        6,
        1,
    )
    assert depth.intrinsics.fx == pytest.approx(390.431, abs=1e-3)
    assert (depth.intrinsics.ppx, depth.intrinsics.ppy) == pytest.approx((331.388, 242.187), abs=1e-3)
    assert (color.intrinsics.fx, color.intrinsics.fy) == pytest.approx((613.204, 613.419), abs=1e-3)
    assert (color.intrinsics.ppx, color.intrinsics.ppy) == pytest.approx((319.939, 239.183), abs=1e-3)
    assert color.intrinsics.model.value == "brown_conrady"
    assert np.linalg.norm(summary.depth_to_color[:3, 3]) * 1000 == pytest.approx(14.3, abs=0.1)
    assert depth.timestamp_domain == "hardware_clock"


def test_cli_json_output_of_a_db3(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "213622070101.db3"
    write_db3(path, make_recording(rng, frames=3))

    assert main(["inspect", str(path), "--json"]) == 0

    report = json.loads(capsys.readouterr().out)
    assert report["device"]["serial"] == "213622070101"
    assert report["container"].startswith("ROS2")
    # the file holds the 3-frame burst after one lead frame (rs.pipeline playback drops leading framesets)
    assert report["lead_frames"] == 1
    assert [(s["kind"], s["frame_count"], s["width"]) for s in report["streams"]] == [
        ("Depth", 4, 424),
        ("Color", 4, 320),
    ]
    assert report["streams"][1]["intrinsics"]["model"] == "inverse_brown_conrady"
    assert report["streams"][0]["span_s"] == pytest.approx(2 * 0.03325 + 1 / 30, abs=1e-6)  # lead: one period earlier


def test_cli_text_output_and_errors(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "a.bag"
    write_bag(path, make_recording(rng, frames=1))
    assert main(["inspect", str(path)]) == 0
    text = capsys.readouterr().out
    assert "serial 213622070101" in text and "Depth 0" in text and "depth->colour" in text

    assert main(["inspect", str(tmp_path / "missing.bag")]) == 1
    assert "missing.bag" in capsys.readouterr().err
