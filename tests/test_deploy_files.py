"""The shipped example configuration is valid as it stands."""

from __future__ import annotations

from pathlib import Path

from cameras.booth_config import load_booth_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_example_booth_config_loads_with_twelve_cameras_in_three_rows() -> None:
    config = load_booth_config(DEPLOY / "booth.example.toml")
    assert [len(row) for row in config.rows] == [4, 4, 4]
    assert config.reference == "213622070101" and config.cube_edge_m == 0.25


def test_example_service_settings_load(monkeypatch) -> None:
    from service.settings import load_settings  # noqa: PLC0415

    monkeypatch.setenv("BOOTH_SETTINGS_FILE", str(DEPLOY / "service.example.toml"))
    settings = load_settings()
    assert str(settings.data_dir) == "/var/lib/booth" and settings.port == 8000
    assert settings.nightly_cron == "0 3 * * *" and settings.auto_publish
