"""The composition root: ``ServiceContext`` holds what a request, the worker or the scheduler uses
(store, publisher, worker, capture desk, camera backend, nightly schedule); ``build_context``
opens and wires them from the settings, with nothing started; ``recover`` is the start-up sweep."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

from cameras.booth_config import load_booth_config
from cameras.interface import CameraBackend, register_backend
from cameras.isolation import IsolatedPool
from service.auth import token_hash
from service.capture_desk import CaptureDesk
from service.nightly import CronSchedule, NightlyHandler, parse_cron
from service.pipeline import DEFAULT_METHOD, booth_feature_params, segmentation_params
from service.publishing import GateMargins, Publisher
from service.settings import Settings, SettingsError
from service.store import Store, open_store
from service.worker import CalibrateHandler, JobKind, Worker, WorkerConfig


@dataclass(eq=False)
class ServiceContext:
    """Everything a request, the worker or the scheduler uses."""

    settings: Settings
    store: Store
    publisher: Publisher
    worker: Worker
    desk: CaptureDesk
    backend: CameraBackend
    schedule: CronSchedule | None
    settings_token_hash: str | None = None
    tasks: list[asyncio.Task[None]] = field(default_factory=list)

    def close(self) -> None:
        self.worker.close(wait=False)
        self.backend.close()
        if self.desk.extractor is not None:
            self.desk.extractor.shutdown()
        self.store.close()


def open_backend(settings: Settings) -> CameraBackend:
    """The booth the settings name: a playback recording set, else the live cameras of booth.toml."""
    if settings.playback_dir is not None:
        from cameras.playback_backend import PlaybackBackend  # noqa: PLC0415 - only the chosen backend loads

        return PlaybackBackend(settings.playback_dir, workers=settings.workers)
    from cameras.live import LiveBackend  # noqa: PLC0415

    booth = load_booth_config(settings.booth_file)
    return LiveBackend(booth, dds_domain=settings.dds_domain, segmentation=segmentation_params(booth))


def worker_config(settings: Settings) -> WorkerConfig:
    return WorkerConfig(
        database=settings.database_path, versions_dir=settings.versions_dir, sessions_dir=settings.sessions_dir,
        workers=settings.workers,
        method=settings.method or DEFAULT_METHOD, auto_publish=settings.auto_publish,
        margins=GateMargins(settings.gate_margin_mm, settings.gate_margin_deg),
        drift_threshold_mm=settings.drift_threshold_mm, drift_threshold_deg=settings.drift_threshold_deg,
        log_format=str(settings.log_format),
    )


def build_context(settings: Settings, backend: CameraBackend | None = None) -> ServiceContext:
    """Open the store and the booth and compose the service (no server, nothing started)."""
    store = open_store(settings.database_path)
    publisher = Publisher(store, settings.versions_dir)
    worker = Worker(store, publisher, worker_config(settings),
                    {JobKind.CALIBRATE: CalibrateHandler(), JobKind.NIGHTLY: NightlyHandler()})
    booth = register_backend(backend if backend is not None else open_backend(settings))
    params = booth_feature_params(booth.booth)
    desk = CaptureDesk(store, booth, settings.sessions_dir, params, settings.min_free_bytes,
                       IsolatedPool(settings.workers))
    schedule = parse_cron(settings.nightly_cron) if settings.nightly_cron else None
    secret = settings.admin_token.get_secret_value().strip() if settings.admin_token else ""
    return ServiceContext(settings, store, publisher, worker, desk, booth, schedule,
                          token_hash(secret) if secret else None)


def check_credentials(context: ServiceContext) -> None:
    """Refuse to start without any usable token outside demo mode."""
    if context.settings.demo or context.settings_token_hash is not None or context.store.active_token_count():
        return
    raise SettingsError(
        f"no API token exists for {context.settings.data_dir}: create one with "
        f"`booth token create --role admin --data {context.settings.data_dir}` (or set BOOTH_ADMIN_TOKEN)"
    )


def recover(context: ServiceContext) -> None:
    """Start-up: jobs, captures and nights a crash left running are failed with the reason (and what an
    interrupted capture or publish wrote is removed); old events pruned."""
    context.worker.recover()
    context.desk.recover()
    context.publisher.sweep_temp_files()
    context.store.fail_running_nights("interrupted: the service stopped during this nightly run")
    context.store.prune_events()
