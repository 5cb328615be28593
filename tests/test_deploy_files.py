"""The shipped deploy files are valid as they stand: configuration, units, container file, install guide."""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from cameras.booth_config import load_booth_config
from service.cli import build_parser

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


def _booth_arguments(command_line: str) -> list[str]:
    """The arguments after ``booth`` in a unit's ExecStart or a container's CMD."""
    words = shlex.split(command_line)
    return words[next(i for i, word in enumerate(words) if word.endswith("booth")) + 1:]


@pytest.mark.parametrize("unit", ["booth.service", "booth-recalibrate.service"])
def test_the_systemd_units_run_commands_the_cli_accepts(unit: str) -> None:
    exec_start = next(line for line in (DEPLOY / unit).read_text().splitlines() if line.startswith("ExecStart="))
    build_parser().parse_args(_booth_arguments(exec_start.removeprefix("ExecStart=")))


def test_the_container_file_installs_every_package_and_runs_a_valid_command() -> None:
    text = (DEPLOY / "Containerfile").read_text()
    copied = set(re.findall(r"^COPY (\S+) ", text, flags=re.MULTILINE))
    packages = tomllib.loads((DEPLOY.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    assert {name.rstrip("*") for name in packages["include"]} | {"pyproject.toml", "constraints.txt"} <= copied
    installs = [line for line in text.splitlines() if "pip install" in line]
    assert installs and all("-e " not in line and "-c /tmp/constraints.txt" in line and ".whl" in line
                            for line in installs), "the image installs the wheel at the tested versions"
    assert "libusb-1.0-0" in text
    cmd = json.loads(re.search(r"^CMD (\[.*\])$", text, flags=re.MULTILINE).group(1))
    build_parser().parse_args(cmd[1:])


def test_the_install_guide_installs_the_wheel_at_the_tested_versions() -> None:
    guide = (DEPLOY / "INSTALL.md").read_text()
    installs = [line for line in guide.splitlines() if re.search(r"pip install (?!--upgrade)", line)]
    assert installs and not [line for line in installs if " -e " in line]
    assert all("-c constraints.txt" in line or "--no-index" in line for line in installs), installs


def test_the_install_guide_names_only_files_that_ship() -> None:
    guide = (DEPLOY / "INSTALL.md").read_text()
    named = set(re.findall(r"/opt/booth/deploy/([\w.@-]+)", guide))
    assert named and all((DEPLOY / name).is_file() for name in named)


def test_the_service_unit_notifies_systemd_and_is_hardened() -> None:
    unit = dict(line.split("=", 1) for line in (DEPLOY / "booth.service").read_text().splitlines()
                if "=" in line and not line.startswith("#") and not line.startswith("DeviceAllow"))
    assert unit["Type"] == "notify" and int(unit["WatchdogSec"]) > 0
    assert unit["NoNewPrivileges"] == "yes" and unit["ProtectSystem"] == "strict" and unit["PrivateTmp"] == "yes"
    data = _booth_arguments(unit["ExecStart"])
    assert unit["ReadWritePaths"] == data[data.index("--data") + 1]  # the one folder it writes
    assert "DeviceAllow=char-usb_device rw" in (DEPLOY / "booth.service").read_text()


def test_the_container_is_healthy_only_while_the_service_is_ready() -> None:
    text = (DEPLOY / "Containerfile").read_text()
    healthcheck = text[text.index("HEALTHCHECK"):].split("\nCMD ")[0]
    assert "/api/ready" in healthcheck and "/api/health" not in healthcheck
