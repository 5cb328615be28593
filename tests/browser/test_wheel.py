"""The built wheel serves the operator page and the API docs by itself (issue 17, packaging).

The project's sources are copied aside (with a marker added to the copy's ``index.html``), built
into a wheel with no index, and the wheel installed without ``-e`` into a fresh virtual environment
whose only other path is the project environment's site-packages (the dependencies; its editable
finder for the checkout is a ``.pth`` file that a plain path entry does not run). That
environment's own ``booth`` command serves a one-camera recording set from a folder outside the
checkout; Chromium loads ``/`` and ``/docs`` from it while every request is recorded and any
request that would leave the machine is refused.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
from playwright.sync_api import Browser, Route

from cameras.bag_writer import write_bag
from tests.browser.conftest import REPO, _free_port
from tests.conftest import make_recording

SOURCES = ("pyproject.toml", "README.md", "calibration", "cameras", "service", "web")
MARK = "<!-- this page was served from the installed wheel -->"
SERIAL = "213622070101"
COMMAND_TIMEOUT_S = 120.0
START_TIMEOUT_S = 180.0  # a hang guard, not a speed: a loaded CI machine may take a minute to start the service
POLL_S = 0.2
LOOPBACK = {"127.0.0.1", "localhost", "[::1]", "::1"}
PACKAGES = ("calibration", "cameras", "service", "web")


def run(command: list[str | Path], cwd: Path, env: dict[str, str] | None = None) -> str:
    done = subprocess.run([str(part) for part in command], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=COMMAND_TIMEOUT_S, check=False)
    assert done.returncode == 0, f"{' '.join(map(str, command))} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@dataclass(frozen=True)
class Installed:
    """The fresh environment with the wheel installed in it."""

    root: Path
    python: Path
    booth: Path
    env: dict[str, str]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    root = tmp_path_factory.mktemp("wheel")
    source = root / "src"
    for name in SOURCES:
        origin = REPO / name
        if origin.is_dir():
            shutil.copytree(origin, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            source.mkdir(exist_ok=True)
            shutil.copy2(origin, source / name)
    index = source / "web" / "index.html"
    index.write_text(index.read_text(encoding="utf-8").replace("</body>", f"{MARK}\n</body>"), encoding="utf-8")
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", root / "dist", source], cwd=root)
    (wheel,) = (root / "dist").glob("booth_calibration-*.whl")

    venv = root / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=root)
    python = venv / "bin" / "python"
    site = Path(run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=root).strip())
    dependencies = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "project-dependencies.pth").write_text("\n".join(sorted(dependencies)) + "\n", encoding="utf-8")
    run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "--ignore-installed",
         "-q", wheel], cwd=root)
    env = {name: value for name, value in os.environ.items() if name not in ("PYTHONPATH", "PYTHONHOME")}
    return Installed(root, python, venv / "bin" / "booth", env | {"BOOTH_NIGHTLY_CRON": ""})


def test_the_installed_packages_come_from_the_wheel_not_the_checkout(installed: Installed) -> None:
    code = f"import importlib; print('\\n'.join(importlib.import_module(m).__file__ for m in {PACKAGES!r}))"
    files = run([installed.python, "-I", "-c", code], cwd=installed.root, env=installed.env).split()
    assert len(files) == len(PACKAGES)
    assert all(Path(file).is_relative_to(installed.root / "venv") for file in files), files


@pytest.fixture(scope="module")
def served(installed: Installed) -> Iterator[str]:
    """``booth serve`` of the installed wheel on a one-camera recording set, outside the checkout."""
    recordings, data = installed.root / "recordings", installed.root / "data"
    (recordings / "h01-c1").mkdir(parents=True)
    (recordings / "booth.toml").write_text(f'[[rows]]\ncameras = ["{SERIAL}"]\n', encoding="utf-8")
    write_bag(recordings / "h01-c1" / f"{SERIAL}.bag", make_recording(np.random.default_rng(3), frames=1,
                                                                        serial=SERIAL))
    run([installed.booth, "token", "create", "--role", "reader", "--data", data], cwd=installed.root,
        env=installed.env)
    port = _free_port()
    log = (installed.root / "serve.log").open("wb")
    process = subprocess.Popen([installed.booth, "serve", "--playback", recordings, "--data", data, "--host",
                                "127.0.0.1", "--port", str(port)], cwd=installed.root, env=installed.env,
                               stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            assert process.poll() is None, (installed.root / "serve.log").read_text(errors="replace")
            try:
                with urllib.request.urlopen(f"{url}/api/health", timeout=5):
                    break
            except (urllib.error.URLError, OSError):
                assert time.monotonic() < deadline, (installed.root / "serve.log").read_text(errors="replace")
                time.sleep(POLL_S)
        yield url
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()


class LoopbackOnly:
    """Records every request of a browser context and refuses any that would leave the machine."""

    def __init__(self) -> None:
        self.requested: list[str] = []
        self.refused: list[str] = []

    def __call__(self, route: Route) -> None:
        self.requested.append(route.request.url)
        if urlsplit(route.request.url).hostname in LOOPBACK:
            route.continue_()
        else:
            self.refused.append(route.request.url)
            route.abort()


def test_the_wheel_serves_the_operator_page_with_no_request_leaving_the_machine(served: str, browser: Browser) -> None:
    network = LoopbackOnly()
    context = browser.new_context()
    try:
        context.route("**/*", network)
        page = context.new_page()
        page.goto(f"{served}/")
        page.locator("#signin-form").wait_for(state="visible")
        assert MARK in page.content(), "the page did not come from the installed wheel"
    finally:
        context.close()

    assert not network.refused, f"requests that would have left the machine: {network.refused}"
    assert any(url.endswith("/app.js") for url in network.requested) and any(
        url.endswith("/styles.css") for url in network.requested)


def test_the_wheel_serves_the_api_docs_with_no_request_leaving_the_machine(served: str, browser: Browser) -> None:
    network = LoopbackOnly()
    context = browser.new_context()
    try:
        context.route("**/*", network)
        page = context.new_page()
        page.goto(f"{served}/docs")
        page.locator(".swagger-ui .opblock").first.wait_for(state="visible", timeout=20_000)
    finally:
        context.close()

    assert not network.refused, f"requests that would have left the machine: {network.refused}"
