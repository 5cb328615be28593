"""The dependency rule of DESIGN.md: ``calibration`` is pure and depends on nothing else of ours."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import calibration

FORBIDDEN = ("pyrealsense2", "fastapi", "uvicorn", "service", "cameras", "sqlite3", "rosbags")


def test_importing_calibration_pulls_in_no_sdk_server_or_io_layer() -> None:
    modules = [f"calibration.{info.name}" for info in pkgutil.iter_modules(calibration.__path__)]
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"loaded = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(loaded))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"calibration imports {result.stdout.strip()}"
    assert len(modules) >= 5


def test_cameras_imports_without_loading_the_sdk() -> None:
    code = (
        "import sys, cameras.recording, cameras.recording_set, cameras.booth_config\n"
        "print('pyrealsense2' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"
