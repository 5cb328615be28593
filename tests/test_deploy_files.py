"""The shipped example configuration is valid as it stands."""

from __future__ import annotations

from pathlib import Path

from cameras.booth_config import load_booth_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_example_booth_config_loads_with_twelve_cameras_in_three_rows() -> None:
    config = load_booth_config(DEPLOY / "booth.example.toml")
    assert [len(row) for row in config.rows] == [4, 4, 4]
    assert config.reference == "213622070101" and config.cube_edge_m == 0.25
