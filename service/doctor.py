"""``booth doctor`` and ``GET /api/doctor``: the booth's health checks (:mod:`cameras.doctor`) where the cameras are.

USB cameras can be opened by one process only, and a running ``booth serve`` holds them (its streaming
manager already keeps every counter the checks read). So the command asks the running service when one
answers at its address (``GET /api/doctor`` with an operator token from ``BOOTH_TOKEN``, or the
settings' ``admin_token``), and opens the cameras itself only when no service runs, with the same
booth.toml and DDS domain ``booth serve`` would use. The service runs one check at a time
(:class:`DoctorDesk`): a request while one runs gets that one's report.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from typing import Any

from cameras.doctor import NETWORK_LINK_MB_S, SETTLE_TIMEOUT_S, WINDOW_S, DoctorReport, Severity, examine, format_report
from cameras.errors import CameraError
from cameras.interface import CameraBackend
from service.settings import Settings
from service.store import ServiceError

TOKEN_VARIABLE = "BOOTH_TOKEN"
PROBE_TIMEOUT_S = 3.0  # GET /api/health of a running service answers in milliseconds
REQUEST_MARGIN_S = 60.0  # beyond the window: the service's checks of every camera's frames on a loaded PC
ANY_ADDRESS = ("0.0.0.0", "::", "")  # a service listening everywhere is asked on loopback
EXIT_HEALTHY, EXIT_FAILED = 0, 1


class DoctorError(ServiceError):
    """Raised when the doctor cannot ask the running service (no token, refused) or the service's answer is
    not a report; names the service's address."""


class DoctorDesk:
    """One doctor check at a time on ``backend``: a request while one runs waits for it and gets its report
    (two checks at once would only halve what each sees of the streams)."""

    def __init__(self, backend: CameraBackend) -> None:
        self.backend = backend
        self._lock = threading.Lock()
        self._running: _Run | None = None

    def check(self, window_s: float = WINDOW_S, link_mb_s: float = NETWORK_LINK_MB_S) -> DoctorReport:
        with self._lock:
            run, mine = self._running, self._running is None
            if mine:
                run = self._running = _Run(threading.Event())
        assert run is not None
        if not mine:
            run.done.wait()
            if run.error is not None:
                raise run.error
            assert run.report is not None
            return run.report
        try:
            run.report = examine(self.backend, window_s, link_mb_s, source="service")
            return run.report
        except Exception as error:
            run.error = error
            raise
        finally:
            with self._lock:
                self._running = None
            run.done.set()


@dataclass(slots=True)
class _Run:
    done: threading.Event
    report: DoctorReport | None = None
    error: Exception | None = None


# --------------------------------------------------------------------------------------------
# The command


def service_url(settings: Settings) -> str:
    """Where the service these settings describe answers (a service on every address: on loopback)."""
    host = "127.0.0.1" if settings.host in ANY_ADDRESS else settings.host
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{settings.port}"


def service_running(url: str) -> bool:
    """Whether a booth service answers ``GET /api/health`` at ``url``."""
    try:
        with urllib.request.urlopen(f"{url}/api/health", timeout=PROBE_TIMEOUT_S) as response:
            return response.status == 200 and "booth" in json.loads(response.read())
    except (OSError, ValueError):
        return False


def ask_service(url: str, token: str, window_s: float, link_mb_s: float) -> dict[str, Any]:
    """The running service's report (``GET /api/doctor``); DoctorError naming the service when it refuses."""
    query = urllib.parse.urlencode({"window_s": window_s, "link_mb_s": link_mb_s})
    request = urllib.request.Request(f"{url}/api/doctor?{query}", headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(request, timeout=window_s + REQUEST_MARGIN_S) as response:
            return json.loads(response.read())
    except urllib.error.HTTPError as error:
        detail = _problem_detail(error)
        if error.code in (401, 403):
            raise DoctorError(f"the service at {url} holds the cameras and refused the token ({detail}): set "
                              f"{TOKEN_VARIABLE} to an operator token (booth token create --role operator)") from error
        raise DoctorError(f"the service at {url} answered {error.code}: {detail}") from error
    except (OSError, ValueError) as error:
        raise DoctorError(f"the service at {url} did not answer the doctor: {error}") from error


def _problem_detail(error: urllib.error.HTTPError) -> str:
    try:
        return str(json.loads(error.read()).get("detail", error.reason))
    except (OSError, ValueError, AttributeError):
        return str(error.reason)


def own_report(settings: Settings, window_s: float, link_mb_s: float) -> dict[str, Any]:
    """Open the booth ``booth serve`` would (booth.toml, DDS domain), check it, close it."""
    from service.context import open_backend  # noqa: PLC0415 - the service's own rule for which booth

    backend = open_backend(settings)
    try:
        backend.open()
        return examine(backend, window_s, link_mb_s, settle_timeout_s=SETTLE_TIMEOUT_S, source="doctor").to_dict()
    finally:
        backend.close()


def token_of(settings: Settings) -> str | None:
    """The token to ask the service with: ``BOOTH_TOKEN``, else the settings' admin token."""
    token = os.environ.get(TOKEN_VARIABLE, "").strip()
    if token:
        return token
    return settings.admin_token.get_secret_value().strip() if settings.admin_token is not None else None


def doctor_command(settings: Settings, as_json: bool, window_s: float = WINDOW_S,
                   link_mb_s: float = NETWORK_LINK_MB_S, url: str | None = None) -> int:
    """``booth doctor``: print the report (JSON or text); exit status 1 when a check failed."""
    url = url or service_url(settings)
    if service_running(url):
        token = token_of(settings)
        if token is None:
            raise DoctorError(f"a booth service runs at {url} and holds the cameras: set {TOKEN_VARIABLE} to an "
                              "operator token (booth token create --role operator) to ask it")
        report = ask_service(url, token, window_s, link_mb_s)
    else:
        try:
            report = own_report(settings, window_s, link_mb_s)
        except CameraError as error:
            raise DoctorError(f"no service answers at {url}, and the cameras could not be opened: {error}") from error
    if not isinstance(report, dict) or "verdict" not in report:
        raise DoctorError(f"the service at {url} answered something that is no doctor's report")
    print(json.dumps(report, indent=2) if as_json else format_report(report), file=sys.stdout)
    return EXIT_FAILED if report["verdict"] == Severity.FAIL else EXIT_HEALTHY
