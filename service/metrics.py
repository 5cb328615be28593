"""``GET /metrics``: the service in Prometheus' text format (prometheus-client).

Every value is read when Prometheus scrapes, from the same sources the API answers from: the
cameras' health, the current calibration's held-out errors, the last nightly run's drift, the jobs
table, the data folder's disk and the readiness checks. Nothing is counted in memory, so the
figures survive restarts and include jobs that ran in other processes (``booth recalibrate``).
Metric names carry their unit (``_mm``, ``_degrees``, ``_seconds``, ``_bytes``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from datetime import datetime
from importlib import metadata
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    InfoMetricFamily,
    Metric,
    StateSetMetricFamily,
)
from prometheus_client.exposition import choose_encoder
from prometheus_client.registry import Collector

from cameras.capture import free_bytes
from cameras.interface import CameraHealth, CameraState
from service.camera_process import resets_today
from service.context import ServiceContext
from service.readiness import Readiness, check_readiness
from service.store import NightlyRunRecord

PACKAGE = "booth-calibration"
# job durations (s): a capture summary takes seconds, a calibration tens of seconds, a bad one minutes
JOB_DURATION_BUCKETS_S = (1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)
CAMERA = ("serial",)


def _gauge(name: str, documentation: str, labels: Sequence[str] = ()) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, documentation, labels=list(labels))


def camera_metrics(health: Mapping[str, CameraHealth], resets: Mapping[str, int | None], now_s: float) -> list[Metric]:
    """Per camera: up, state, age of the last frame, dropped frames, resets (24 h), temperature."""
    up = _gauge("booth_camera_up", "1 when the camera is connected and not failed", CAMERA)
    state = StateSetMetricFamily("booth_camera_state", "the camera's state", labels=list(CAMERA))
    age = _gauge("booth_camera_last_frame_age_seconds", "seconds since the camera's last delivered frame", CAMERA)
    dropped = CounterMetricFamily("booth_camera_dropped_frames", "frame-number gaps seen in the camera's bursts",
                                  labels=list(CAMERA))
    reset = _gauge("booth_camera_resets_24h", "hardware resets of the camera in the last 24 h (live booth)", CAMERA)
    temperature = _gauge("booth_camera_temperature_celsius", "projector/ASIC temperature", CAMERA)
    for serial, camera in health.items():
        up.add_metric([serial], float(camera.connected and camera.state is not CameraState.FAILED))
        state.add_metric([serial], {str(value): camera.state is value for value in CameraState})
        if camera.last_frame_time_s is not None:
            age.add_metric([serial], max(0.0, now_s - camera.last_frame_time_s))
        dropped.add_metric([serial], float(camera.dropped_frames))
        if resets.get(serial) is not None:
            reset.add_metric([serial], float(resets[serial] or 0))
        if camera.temperature_c is not None:
            temperature.add_metric([serial], camera.temperature_c)
    return [up, state, age, dropped, reset, temperature]


def calibration_metrics(context: ServiceContext) -> list[Metric]:
    """The current version and, per camera, its held-out error (the calibration's own verdict)."""
    version = _gauge("booth_calibration_current_version", "the calibration version other systems are served")
    heldout_mm = _gauge("booth_camera_heldout_error_mm", "the current calibration's held-out error", CAMERA)
    heldout_deg = _gauge("booth_camera_heldout_error_degrees", "the current calibration's held-out error", CAMERA)
    current = context.publisher.current()
    if current is not None:
        version.add_metric([], float(current.record.version))
        for camera in current.document.cameras:
            if camera.heldout_mm is not None:
                heldout_mm.add_metric([camera.serial], camera.heldout_mm)
            if camera.heldout_deg is not None:
                heldout_deg.add_metric([camera.serial], camera.heldout_deg)
    return [version, heldout_mm, heldout_deg]


def _last_measured_night(nights: Sequence[NightlyRunRecord]) -> NightlyRunRecord | None:
    measured = [night for night in nights if night.details.get("drift")]
    return max(measured, key=lambda night: night.started_at) if measured else None


def nightly_metrics(nights: Sequence[NightlyRunRecord]) -> list[Metric]:
    """The last nightly run that measured drift: each camera's drift against the calibration in use."""
    drift_mm = _gauge("booth_camera_drift_mm", "drift at the last nightly check (median disagreement with the "
                      "other cameras at the parked cube)", CAMERA)
    drift_deg = _gauge("booth_camera_drift_degrees", "drift at the last nightly check", CAMERA)
    last = _gauge("booth_nightly_last_run_timestamp_seconds", "when the last nightly run started", ("status",))
    night = _last_measured_night(nights)
    if night is not None:
        for row in night.details["drift"]:
            if row.get("mm") is not None:
                drift_mm.add_metric([row["serial"]], float(row["mm"]))
            if row.get("deg") is not None:
                drift_deg.add_metric([row["serial"]], float(row["deg"]))
    if nights:
        newest = max(nights, key=lambda record: record.started_at)
        last.add_metric([newest.status], _epoch_s(newest.started_at))
    return [drift_mm, drift_deg, last]


def job_metrics(counts: Sequence[tuple[str, str, int]], durations: Sequence[tuple[str, str, float]]) -> list[Metric]:
    """Jobs by kind and status, and a histogram of the finished ones' durations."""
    jobs = _gauge("booth_jobs", "jobs by kind and status", ("kind", "status"))
    for kind, status, count in counts:
        jobs.add_metric([kind, status], float(count))
    histogram = HistogramMetricFamily("booth_job_duration_seconds", "run time of finished jobs",
                                      labels=["kind", "status"])
    groups: dict[tuple[str, str], list[float]] = {}
    for kind, status, seconds in durations:
        groups.setdefault((kind, status), []).append(seconds)
    for (kind, status), values in sorted(groups.items()):
        buckets = [(f"{bound:g}", float(sum(value <= bound for value in values))) for bound in JOB_DURATION_BUCKETS_S]
        buckets.append(("+Inf", float(len(values))))
        histogram.add_metric([kind, status], buckets, sum(values))
    return [jobs, histogram]


def readiness_metrics(readiness: Readiness) -> list[Metric]:
    ready = _gauge("booth_ready", "1 when every readiness check passes (GET /api/ready answers 200)")
    ready.add_metric([], float(readiness.ready))
    checks = _gauge("booth_check_ok", "1 when this readiness check passes", ("check",))
    for check in readiness.checks:
        checks.add_metric([str(check.name)], float(check.ok))
    return [ready, checks]


def disk_metrics(free: int, minimum: int) -> list[Metric]:
    free_metric = _gauge("booth_data_free_bytes", "free space on the data folder's disk")
    free_metric.add_metric([], float(free))
    minimum_metric = _gauge("booth_data_min_free_bytes", "free space a capture must leave (setting min_free_bytes)")
    minimum_metric.add_metric([], float(minimum))
    return [free_metric, minimum_metric]


def _epoch_s(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


class ServiceCollector(Collector):
    """Collects every metric of the service at scrape time."""

    def __init__(self, context: ServiceContext, clock: Any = time.time) -> None:
        self.context = context
        self.clock = clock

    def collect(self) -> Iterator[Metric]:
        context = self.context
        info = InfoMetricFamily("booth_service", "the service's package and booth")
        info.add_metric([], {"version": _package_version(), "booth": context.backend.name})
        yield info
        health = context.backend.health()
        resets = {serial: resets_today(context.backend, serial) for serial in health}
        yield from camera_metrics(health, resets, self.clock())
        yield from calibration_metrics(context)
        yield from nightly_metrics(context.store.nights())
        yield from job_metrics(context.store.job_counts(), context.store.job_durations())
        yield from disk_metrics(free_bytes(context.settings.data_dir), context.settings.min_free_bytes)
        yield from readiness_metrics(check_readiness(context))


def _package_version() -> str:
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        return "unknown"


def render_metrics(context: ServiceContext, accept: str = "") -> tuple[bytes, str]:
    """Every metric in the format the ``Accept`` header asks for (Prometheus text by default) and its
    content type (blocking: reads the database and asks the cameras)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(context))
    encoder, content_type = choose_encoder(accept)
    return encoder(registry), content_type
