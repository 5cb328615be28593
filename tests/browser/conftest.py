"""Browser-test fixtures: the service in a subprocess on the quick virtual booth, and headless Chromium.

The browser is Debian's ``chromium`` package driven by Playwright for Python (``pip install
playwright`` gives the driver; no browser is ever downloaded). Without either the tests skip and
say what to install. Two services run side by side on free loopback ports: ``main_service`` on
the quick booth (auto-publish off, so the operator publishes) and ``broken_service`` on a copy of
it where one camera's recording of h01-c1 is missing and another's is corrupt.

Screenshots go to ``tests/browser/artifacts/`` (override with ``BOOTH_BROWSER_ARTIFACTS``); with
``BOOTH_UPDATE_SCREENSHOTS=1`` the ones the README shows are also written to ``docs/screenshots/``.
Measured figures are printed at the end of the run and saved as ``artifacts/metrics.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

try:
    from playwright.sync_api import Browser, BrowserContext, Locator, Page, Playwright, sync_playwright
except ImportError:  # the tests skip and say what to install
    sync_playwright = None

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path(os.environ.get("BOOTH_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
ARTIFACTS = Path(os.environ.get("BOOTH_BROWSER_ARTIFACTS", Path(__file__).parent / "artifacts"))
SCREENSHOTS = REPO / "docs" / "screenshots"
UPDATE_SCREENSHOTS = os.environ.get("BOOTH_UPDATE_SCREENSHOTS", "") == "1"
VIEWPORT = {"width": 1280, "height": 860}
PALETTE_COLOURS = 256  # the README's screenshots are palette PNGs
QUICK_SEED = 7
SYNTH_WORKERS = 2
START_TIMEOUT_S = 90.0  # service start-up (imports, playback workers reading every device)
POLL_S = 0.2
STOP_TIMEOUT_S = 15.0
MISSING = ("h01-c1", "213622070203")  # removed from the broken set: that camera did not record it
CORRUPT = ("h01-c1", "213622070302")  # overwritten with bytes that are no recording
CORRUPT_BYTES = 4096

METRICS: dict[str, Any] = {}  # figures the tests measured; printed in the terminal summary


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not METRICS:
        return
    terminalreporter.section("operator page: measured in the browser")
    for name, value in METRICS.items():
        terminalreporter.write_line(f"{name}: {value}")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "metrics.json").write_text(json.dumps(METRICS, indent=2) + "\n", encoding="utf-8")


def record_metric(name: str, value: Any) -> None:
    METRICS[name] = value


def save_screenshot(page: Page, name: str, readme: bool = False, full_page: bool = False) -> Path:
    """A PNG of the page in the artefacts folder (and in docs/screenshots when updating the README's)."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    if readme and UPDATE_SCREENSHOTS:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        small_png(path, SCREENSHOTS / f"{name}.png")
    return path


def small_png(source: Path, target: Path) -> None:
    """A 256-colour copy of a screenshot (a third of the size; text and states stay sharp)."""
    from PIL import Image  # noqa: PLC0415 - Pillow comes with matplotlib; only needed when updating docs

    with Image.open(source) as image:
        image.convert("RGB").quantize(colors=PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT).save(
            target, optimize=True)


def save_element_screenshot(locator: Locator, name: str) -> Path:
    """A PNG of one element in the artefacts folder."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    locator.screenshot(path=str(path))
    return path


# ---------------------------------------------------------------------------------------------
# The service


def _booth_command() -> list[str]:
    script = Path(sys.executable).with_name("booth")
    if script.is_file():
        return [str(script)]
    found = shutil.which("booth")
    if found:
        return [found]
    return [sys.executable, "-m", "service.cli"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _token_process(data: Path, role: str) -> subprocess.Popen[str]:
    data.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([*_booth_command(), "token", "create", "--role", role, "--data", str(data)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def _token_of(process: subprocess.Popen[str], role: str) -> str:
    out, err = process.communicate(timeout=START_TIMEOUT_S)
    assert process.returncode == 0, f"booth token create --role {role} failed: {err}"
    return out.strip().splitlines()[-1]


class TokenMaker:
    """``booth token create --role R --data DIR`` for several data folders, run while other set-up goes on.

    Folders run side by side; within one folder the first token is made alone, because it creates
    the database (two processes migrating one new database at once collide).
    """

    def __init__(self, wanted: dict[Path, tuple[str, ...]]) -> None:
        self.wanted = wanted
        self.first = {data: _token_process(data, roles[0]) for data, roles in wanted.items()}

    def tokens(self) -> dict[Path, dict[str, str]]:
        """Wait for every token (printed on the command's last line)."""
        tokens: dict[Path, dict[str, str]] = {data: {} for data in self.wanted}
        for data, process in self.first.items():
            tokens[data][self.wanted[data][0]] = _token_of(process, self.wanted[data][0])
        rest = {(data, role): _token_process(data, role) for data, roles in self.wanted.items() for role in roles[1:]}
        for (data, role), process in rest.items():
            tokens[data][role] = _token_of(process, role)
        return tokens


@dataclass
class Service:
    """``booth serve`` in a subprocess on 127.0.0.1 and a free port."""

    name: str
    recordings: Path
    data: Path
    tokens: dict[str, str]
    env: dict[str, str] = field(default_factory=dict)
    port: int = 0
    process: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.port = _free_port()
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.log_path = ARTIFACTS / f"service-{self.name}.log"
        env = {**os.environ, "BOOTH_NIGHTLY_CRON": "", **self.env}
        with self.log_path.open("wb") as log:
            self.process = subprocess.Popen(
                [*_booth_command(), "serve", "--playback", str(self.recordings), "--data", str(self.data),
                 "--host", "127.0.0.1", "--port", str(self.port)],
                stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env)

    def wait_ready(self) -> None:
        assert self.process is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                pytest.fail(f"booth serve ({self.name}) exited with {self.process.returncode}:\n{self.log_tail()}")
            try:
                status, _, _ = self.request("/api/health")
                if status == 200:
                    return
            except OSError:
                pass
            time.sleep(POLL_S)
        pytest.fail(f"booth serve ({self.name}) did not answer within {START_TIMEOUT_S} s:\n{self.log_tail()}")

    def log_tail(self, lines: int = 40) -> str:
        if self.log_path is None or not self.log_path.is_file():
            return ""
        return "\n".join(self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])

    def request(self, path: str, role: str | None = None, method: str = "GET",
                body: dict[str, Any] | None = None) -> tuple[int, dict[str, str], bytes]:
        """One HTTP request (status, lower-case headers, body); errors are answers, not exceptions."""
        headers = {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        request = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                return response.status, {k.lower(): v for k, v in response.headers.items()}, response.read()
        except urllib.error.HTTPError as error:
            with error:
                return error.code, {k.lower(): v for k, v in error.headers.items()}, error.read()

    def json(self, path: str, role: str = "operator") -> Any:
        status, _, body = self.request(path, role)
        assert status == 200, f"GET {path}: {status} {body[:300]!r}"
        return json.loads(body)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=STOP_TIMEOUT_S)


@pytest.fixture(scope="session")
def browser_tools() -> None:
    """Skip (naming what to install) when Playwright or the system Chromium is missing."""
    if sync_playwright is None:
        pytest.skip("Playwright for Python is not installed: `.venv/bin/pip install playwright` (the dev extra has "
                    "it); do not run `playwright install`: the tests use Debian's chromium")
    if not CHROMIUM.is_file():
        pytest.skip(f"no Chromium at {CHROMIUM}: `apt-get install -y chromium` (Debian's package; "
                    "or set BOOTH_CHROMIUM to its path)")


def make_quick_set(root: Path) -> Path:
    """The quick virtual booth (4 heights x 2 captures, 12 cameras) as a recording set."""
    from cameras.synth import synthesize  # noqa: PLC0415 - only when the browser tests run

    synthesize(root, scenario="quick", seed=QUICK_SEED, workers=SYNTH_WORKERS)
    return root


def make_broken_set(quick: Path, root: Path) -> Path:
    """A copy of ``quick`` (hard links) with one camera's recording missing and another's corrupt."""
    shutil.copytree(quick, root, copy_function=os.link)
    (root / MISSING[0] / f"{MISSING[1]}.bag").unlink()
    corrupt = root / CORRUPT[0] / f"{CORRUPT[1]}.bag"
    corrupt.unlink()  # a new file: the hard-linked original stays intact
    corrupt.write_bytes(bytes(range(256)) * (CORRUPT_BYTES // 256))
    return root


@pytest.fixture(scope="session")
def services(browser_tools: None, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Service]]:
    """The services, started side by side (tokens are made while the virtual booth renders). A
    recorded booth hands out each capture once, so the downloads tests, which calibrate a version
    of their own, get their own service on the same recordings."""
    base = tmp_path_factory.mktemp("browser")
    main_data, broken_data, downloads_data = base / "main-data", base / "broken-data", base / "downloads-data"
    maker = TokenMaker({main_data: ("operator", "reader"), broken_data: ("operator",),
                        downloads_data: ("operator", "reader")})
    quick = make_quick_set(base / "quick")
    broken = make_broken_set(quick, base / "broken-set")
    tokens = maker.tokens()
    running = {
        "main": Service("main", quick, main_data, tokens[main_data], env={"BOOTH_AUTO_PUBLISH": "false"}),
        "broken": Service("broken", broken, broken_data, tokens[broken_data]),
        "downloads": Service("downloads", quick, downloads_data, tokens[downloads_data]),
    }
    try:
        for service in running.values():
            service.start()
        for service in running.values():
            service.wait_ready()
        yield running
    finally:
        for service in running.values():
            service.stop()


@pytest.fixture(scope="session")
def main_service(services: dict[str, Service]) -> Service:
    return services["main"]


@pytest.fixture(scope="session")
def downloads_service(services: dict[str, Service]) -> Service:
    return services["downloads"]


@pytest.fixture(scope="session")
def broken_service(services: dict[str, Service]) -> Service:
    return services["broken"]


# ---------------------------------------------------------------------------------------------
# The browser


# package scope, not session: the sync driver keeps an event loop running on the main thread until
# it stops, and tests of other packages that call asyncio.run() must not meet it
@pytest.fixture(scope="package")
def playwright(browser_tools: None) -> Iterator[Playwright]:
    assert sync_playwright is not None
    with sync_playwright() as driver:
        yield driver


@pytest.fixture(scope="package")
def browser(playwright: Playwright) -> Iterator[Browser]:
    launched = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    try:
        yield launched
    finally:
        launched.close()


@dataclass
class PageLog:
    """What the page said: console messages and uncaught errors."""

    console: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def noise(self) -> list[str]:
        """Everything but the browser's own line for an HTTP error answer (the page logs nothing)."""
        return [m for m in self.console if "Failed to load resource" not in m] + self.errors


@pytest.fixture
def context(browser: Browser) -> Iterator[BrowserContext]:
    created = browser.new_context(viewport=VIEWPORT, service_workers="block")
    created.set_default_timeout(20_000)
    try:
        yield created
    finally:
        created.close()


@pytest.fixture
def page_log() -> PageLog:
    return PageLog()


@pytest.fixture
def page(context: BrowserContext, page_log: PageLog) -> Page:
    opened = context.new_page()
    opened.on("console", lambda message: page_log.console.append(f"{message.type}: {message.text}"))
    opened.on("pageerror", lambda error: page_log.errors.append(f"pageerror: {error}"))
    return opened
