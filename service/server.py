"""The commands that run the service: ``booth serve``, ``booth demo`` and ``booth recalibrate``.

This module is imported only by them (it loads the server).
"""

from __future__ import annotations

import gc
import signal
import socket
from collections.abc import Sequence
from pathlib import Path

import uvicorn

from service import systemd
from service.app import create_app
from service.context import build_context
from service.logs import configure_logging, log_config
from service.settings import Settings, SettingsError
from service.store import open_store

DEMO_SCENARIO = "standard"
DEMO_SEED = 1
DEMO_RECORDINGS = "recordings"


class NotifyingServer(uvicorn.Server):
    """uvicorn telling systemd (``Type=notify``) when it listens and when it stops."""

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started:  # the lifespan ran (store, booth, worker) and the socket is bound
            systemd.notify("READY=1", "STATUS=serving")

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        systemd.notify("STOPPING=1")
        await super().shutdown(sockets)
        # after a graceful stop, exit normally (status 0, Python's clean-up run) instead of uvicorn
        # raising SIGTERM again, which skips it (the semaphores of the worker pools leak)
        self._captured_signals = [sig for sig in self._captured_signals if sig != signal.SIGTERM]


def serve_command(settings: Settings, banner: Sequence[str] = ()) -> int:
    """Run the service with uvicorn until interrupted."""
    store = open_store(settings.database_path)
    try:
        if not settings.demo and settings.admin_token is None and not store.active_token_count():
            raise SettingsError(
                f"no API token exists for {settings.data_dir}: create one first with "
                f"`booth token create --role admin --data {settings.data_dir}`"
            )
    finally:
        store.close()
    print(f"booth service on http://{settings.host}:{settings.port}/ (API docs at /docs), data in {settings.data_dir}")
    for line in banner:
        print(line)
    app = create_app(settings)
    gc.freeze()  # the imports' objects (numpy, open3d, FastAPI) leave the collector's work: shorter pauses
    config = uvicorn.Config(app, host=settings.host, port=settings.port,
                            log_config=log_config(settings.log_format, settings.log_level))
    NotifyingServer(config).run()
    return 0




def demo_command(data_dir: Path, host: str | None = None, port: int | None = None) -> int:
    """Render the standard virtual booth under ``data_dir`` if absent, then serve it in demo mode."""
    from cameras.synth import synthesize  # noqa: PLC0415
    from service.auth import create_token  # noqa: PLC0415
    from service.progress import ProgressBar  # noqa: PLC0415
    from service.settings import load_settings  # noqa: PLC0415
    from service.store import Role  # noqa: PLC0415

    recordings = Path(data_dir) / DEMO_RECORDINGS
    if not (recordings / "booth.toml").is_file():
        recordings.parent.mkdir(parents=True, exist_ok=True)
        summary = synthesize(recordings, scenario=DEMO_SCENARIO, seed=DEMO_SEED,
                             progress=ProgressBar(f"rendering {DEMO_SCENARIO}"))
        print(f"rendered {summary.recordings} recordings into {recordings}")
    settings = load_settings(settings_file=None, data_dir=Path(data_dir), playback_dir=recordings, demo=True,
                             nightly_cron="", log_format="text",
                             host=host, port=port)
    store = open_store(settings.database_path)
    try:
        _token_id, token = create_token(store, Role.OPERATOR, "demo")
    finally:
        store.close()
    return serve_command(settings, [f"demo operator token (Authorization: Bearer ...): {token}"])


def recalibrate_command(settings: Settings) -> int:
    """``booth recalibrate``: tonight's nightly run, now, in this process; prints what it did and why."""
    from service.nightly import local_now, recalibrate_now  # noqa: PLC0415

    configure_logging(settings.log_format, settings.log_level)
    context = build_context(settings)
    try:
        context.backend.open()
        record = recalibrate_now(context, local_now(), context.schedule)
    finally:
        context.close()
    if record is None:
        print("tonight's nightly run has already been done (see GET /api/nightly)")
        return 0
    print(f"nightly {record.slot}: {record.status}; {record.action}: {record.reason}")
    return 0 if record.status in ("succeeded", "skipped") else 1
