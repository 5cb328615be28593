"""booth.toml: valid files round-trip; every invalid key or value is named in the error."""

from __future__ import annotations

from pathlib import Path

import pytest

from cameras.booth_config import BoothConfig, booth_config_to_toml, load_booth_config
from cameras.errors import BoothConfigError
from cameras.interface import capture_settings

ROWS = (("213622070101", "213622070102"), ("213622070201", "213622070202"))


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "booth.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_round_trip_keeps_every_field(tmp_path: Path) -> None:
    config = BoothConfig(
        rows=ROWS,
        reference="213622070102",
        cube_edge_m=0.25,
        depth_scale={"213622070201": 0.995},
        segmentation={"hue_min": 35.0},
    )
    loaded = load_booth_config(_write(tmp_path, booth_config_to_toml(config)))
    assert loaded == config
    assert loaded.position_of("213622070202") == (2, 2)


def test_reference_defaults_to_first_camera_of_first_row(tmp_path: Path) -> None:
    loaded = load_booth_config(_write(tmp_path, '[[rows]]\ncameras = ["a", "b"]\n'))
    assert loaded.reference == "a" and loaded.cube_edge_m == 0.25


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ('colour = 1\n[[rows]]\ncameras = ["a"]\n', "colour: unknown key"),
        ('[cube]\nedge_mm = 250\n[[rows]]\ncameras = ["a"]\n', "cube.edge_mm: unknown key"),
        ('[cube]\nedge_m = -1\n[[rows]]\ncameras = ["a"]\n', "cube.edge_m"),
        ('reference = "zz"\n[[rows]]\ncameras = ["a"]\n', "reference camera zz"),
        ('[[rows]]\ncameras = ["a", "a"]\n', "camera a appears in more than one place"),
        ('[[rows]]\ncameras = ["a"]\n[depth_scale]\n"a" = 9.0\n', "depth_scale"),
        ('[[rows]]\ncameras = ["a"]\n[depth_scale]\n"b" = 1.0\n', "camera b, which is not in any row"),
        ("reference = 'a'\n", "rows"),
        ("[[rows]\n", "not valid TOML"),
        ('[[rows]]\ncameras = ["a"]\n[segmentation]\nhue_min = nan\n', "segmentation.hue_min: Input should be"),
        ('[[rows]]\ncameras = ["a"]\n[depth_scale]\n"a" = inf\n', "depth_scale.a: Input should be a finite"),
    ],
)
def test_invalid_booth_file_names_the_key(tmp_path: Path, text: str, named: str) -> None:
    with pytest.raises(BoothConfigError, match=r"booth\.toml") as error:
        load_booth_config(_write(tmp_path, text))
    assert named in str(error.value)


def test_missing_booth_file(tmp_path: Path) -> None:
    with pytest.raises(BoothConfigError, match="not found"):
        load_booth_config(tmp_path / "booth.toml")


def test_a_capture_setting_that_is_not_finite_is_named(tmp_path: Path) -> None:
    with pytest.raises(BoothConfigError, match=r"capture\.frame_timeout_s: Input should be a finite number"):
        load_booth_config(_write(tmp_path, '[[rows]]\ncameras = ["a"]\n[capture]\nframe_timeout_s = inf\n'))
    booth = BoothConfig(rows=(("a",),), reference="a", capture={"frame_timeout_s": float("nan")})  # built in code
    with pytest.raises(BoothConfigError, match=r"capture\.frame_timeout_s: Input should be a finite number"):
        capture_settings(booth)
