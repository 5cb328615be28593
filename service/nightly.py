"""Nightly re-check and recalibration, and the in-process scheduler that runs it once per night.

A night: capture the parked cube (``nightly_captures`` captures at ``nightly_height``) into a
nightly session, then a ``nightly`` job measures every camera's drift against the current
calibration: at each parked capture the camera's cube, mapped with the current extrinsics, is
compared with the cube the other cameras fix (cube-centre distance in mm, rotation angle modulo the
cube's symmetries in deg), with its uncertainty from the capture's noise, the faces and points
seen (a partial view counts in the directions it fixes) and the calibration's own held-out error,
so one bumped camera stands out while the others agree (``calibration.drift``). No camera both
over ``drift_threshold_mm`` / ``_deg`` and significantly so: nothing changes. Otherwise the
booth is recalibrated from the last full session together with tonight's captures: each drifted
camera is first re-located on the parked cube against the cameras that did not move (the
correction its disagreement implies, in the directions its views fix), its old observations are
carried into its new frame by that rigid motion, and the whole booth is solved again. The
candidate is published only when the quality gate passes: every booth camera solved, and no
camera disagreeing with the others on tonight's captures more than under the current
calibration, beyond the margins. Whatever happens, the run
is recorded (action, reason, per-camera drift) and the current version stays valid.

The scheduler evaluates a 5-field cron expression in local time; a night is claimed by inserting
its slot into ``nightly_runs``, so it runs exactly once across restarts and processes; a slot
missed while the service was down is caught up when it starts within ``nightly_grace_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, tzinfo
from pathlib import Path
from typing import TYPE_CHECKING, Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
from croniter import CroniterBadCronError, croniter

from calibration import drift
from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection, correct_observations
from calibration.drift import CalibrationSigma, CameraDrift, moved_cameras
from calibration.graph_calibration import GraphParams, calibrate_paper
from calibration.observation import CubeObservation, RejectedObservation
from calibration.refinement import RefinementParams
from calibration.transforms import apply_transform, invert_transform, rotation_angle_deg, translation_distance_m
from cameras.errors import CameraError
from cameras.recording_set import RecordingSet, open_recording_set
from service.calibration_views import calibration_views
from service.extrinsics_document import ExtrinsicsDocument, document_from_result
from service.pipeline import booth_feature_params, depth_intrinsics, extract_observations, refine
from service.publishing import CameraScore, Publisher, current_decision, quality_gate
from service.store import JobRecord, JobStatus, NightlyRunRecord, ServiceError, Store, utc_now
from service.worker import JobContext, JobKind, JobOutcome, JobRefusedError, JobSpec, Worker, check_usable

if TYPE_CHECKING:
    from service.context import ServiceContext

logger = logging.getLogger(__name__)
M_TO_MM = 1000.0
UNCHANGED_MM = 0.01  # a pose this close to the session's needs no correction of its old observations
UNCHANGED_DEG = 0.001
SCHEDULER_MAX_SLEEP_S = 60.0  # the scheduler re-reads the clock at least this often (clock changes, DST)
GLOBAL_METHOD = "global"  # the pipeline's refined method; anything else re-solves with the paper's graph
NIGHTLY_PREFIX = "night"  # tonight's positions are renamed night-<name> beside the session's
CRON_FIELD_NAMES = ("minute", "hour", "day of month", "month", "day of week")  # croniter's seconds: not offered
CRON_FIELD_COUNT = len(CRON_FIELD_NAMES)
CRON_MACROS = ("@yearly", "@annually", "@monthly", "@weekly", "@daily", "@midnight", "@hourly")
LOCALTIME = Path("/etc/localtime")


class CronError(ServiceError, ValueError):
    """Raised when a cron expression is malformed; names the field (a ValueError for the settings)."""


# --------------------------------------------------------------------------------------------
# Cron


@dataclass(frozen=True, slots=True)
class CronSchedule:
    """A cron expression (``minute hour day-of-month month day-of-week``, names like ``MON`` or ``JAN``,
    or a macro like ``@daily``) evaluated by croniter in the local time of the datetimes it is given."""

    expression: str

    def previous(self, now: datetime) -> datetime:
        """The latest slot at or before ``now`` (aware, local time)."""
        if self._matches(now):
            return now.replace(second=0, microsecond=0)
        return croniter(self.expression, now).get_prev(datetime)

    def next(self, now: datetime) -> datetime:
        """The first slot after ``now``."""
        return croniter(self.expression, now).get_next(datetime)

    def _matches(self, now: datetime) -> bool:
        return bool(croniter.match(self.expression, now.replace(second=0, microsecond=0)))


def parse_cron(expression: str) -> CronSchedule:
    """Check a cron expression: 5 fields or one of the macros (``@daily``, ``@weekly``, ...)."""
    text = " ".join(expression.split())
    if text.startswith("@"):
        if text not in CRON_MACROS:
            raise CronError(f"cron {expression!r}: unknown macro (use one of {', '.join(CRON_MACROS)})")
    elif len(text.split()) != CRON_FIELD_COUNT:
        raise CronError(f"cron {expression!r}: needs 5 fields (minute hour day-of-month month day-of-week)")
    try:
        croniter(text)
    except (CroniterBadCronError, ValueError) as error:
        raise CronError(f"cron {expression!r}: {_bad_field(text) or error}") from error
    return CronSchedule(text)


def _bad_field(text: str) -> str:
    """Which field of a 5-field expression croniter refuses, to name it ("" when none alone is)."""
    parts = text.split()
    for index, name in enumerate(CRON_FIELD_NAMES if len(parts) == CRON_FIELD_COUNT else ()):
        alone = " ".join(part if other == index else "*" for other, part in enumerate(parts))
        try:
            croniter(alone)
        except (CroniterBadCronError, ValueError):
            return f"the {name} field {parts[index]!r} is not a valid value, list, range or step"
    return ""


def slot_key(slot: datetime) -> str:
    """The key a night is claimed by: its scheduled local wall-clock time, to the minute, without the
    UTC offset, so the hour the clock repeats when summer time ends is still one night."""
    return slot.replace(tzinfo=None).isoformat(timespec="minutes")


def due_slot(schedule: CronSchedule, now: datetime, grace_s: float) -> datetime | None:
    """The slot to run now: the latest one at or before ``now`` if it is at most ``grace_s`` old."""
    slot = schedule.previous(now)
    return slot if now.timestamp() - slot.timestamp() <= grace_s else None  # real seconds, also across DST


def local_now() -> datetime:
    """Now, in the system's time zone with its daylight-saving rules (``/etc/localtime``, or ``$TZ``)."""
    return datetime.now(_local_zone())


def _local_zone() -> tzinfo:
    name = os.environ.get("TZ", "").removeprefix(":")
    with contextlib.suppress(ValueError, OSError, ZoneInfoNotFoundError):
        if name:
            return ZoneInfo(name)
        with LOCALTIME.open("rb") as file:
            return ZoneInfo.from_file(file, key="localtime")
    zone = datetime.now().astimezone().tzinfo  # a fixed offset: right except across a change of offset
    return zone if zone is not None else UTC


# --------------------------------------------------------------------------------------------
# Drift


def calibration_sigma(document: ExtrinsicsDocument) -> dict[str, CalibrationSigma]:
    """How well the calibration predicts each camera's cube at a new capture: its held-out error
    (the global method), else its residuals (the paper method); cameras with neither are left to
    ``calibration.drift``'s default."""
    sigma = {}
    for camera in document.cameras:
        mm, deg = camera.heldout_mm, camera.heldout_deg
        if mm is None or deg is None:
            mm, deg = camera.residual_mm, camera.residual_deg
        if mm is not None and deg is not None:
            sigma[camera.serial] = CalibrationSigma(float(mm), float(deg))
    return sigma


def measure_drift(observations: Sequence[CubeObservation], document: ExtrinsicsDocument,
                  serials: Sequence[str]) -> dict[str, CameraDrift]:
    """Every booth camera's drift on the parked captures under one calibration (see ``calibration.drift``)."""
    return drift.measure_drift(observations, document.transforms(), serials, calibration_sigma(document))


def drift_dict(camera: CameraDrift) -> dict[str, Any]:
    """One camera's drift as the night's record holds it (mm, deg, their 1-sigma, significance)."""
    return {"serial": camera.serial, "mm": camera.mm, "deg": camera.deg, "sigma_mm": camera.sigma_mm,
            "sigma_deg": camera.sigma_deg, "significance": camera.significance, "captures": camera.captures,
            "faces": camera.faces, "note": camera.note}


# --------------------------------------------------------------------------------------------
# Relocation and recalibration


def carry_observation(observation: CubeObservation, new_from_old: np.ndarray) -> CubeObservation:
    """An observation as the camera would make it after moving by ``new_from_old`` (4, 4)."""
    rotation = new_from_old[:3, :3]
    faces = tuple(
        dataclasses.replace(face, normal=rotation @ face.normal,
                            centroid=apply_transform(new_from_old, face.centroid[None])[0],
                            points=apply_transform(new_from_old, face.points))
        for face in observation.faces
    )
    planes = tuple(plane.transformed(new_from_old) for plane in observation.scene_planes)  # floor and walls too
    return dataclasses.replace(observation, camera_from_cube=new_from_old @ observation.camera_from_cube, faces=faces,
                               scene_planes=planes)


def corrected(observations: Sequence[CubeObservation], document: ExtrinsicsDocument,
              intrinsics: Mapping[str, Intrinsics]) -> list[CubeObservation]:
    """Observations with the document's per-camera depth corrections applied (the global method's),
    so they are measured as that calibration measured its own; unchanged without corrections."""
    corrections = {c.serial: DepthCorrection.from_dict(c.depth_correction) for c in document.cameras
                   if c.depth_correction}
    return correct_observations(observations, corrections, intrinsics) if corrections else list(observations)


def _unchanged(a: np.ndarray, b: np.ndarray) -> bool:
    return translation_distance_m(a, b) * M_TO_MM < UNCHANGED_MM and rotation_angle_deg(a, b) < UNCHANGED_DEG


@dataclass(frozen=True, slots=True, eq=False)
class Recalibration:
    """The candidate of a night: its document, the cameras moved, and what could not be re-located."""

    document: ExtrinsicsDocument
    relocated: dict[str, np.ndarray]
    not_relocated: tuple[str, ...]
    views: dict[str, Any]  # the result view's histograms and merged cloud, as a calibration job's report has them


def recalibrate(session_observations: Sequence[CubeObservation], rejected: Sequence[RejectedObservation],
                parked: Sequence[CubeObservation], recordings: RecordingSet, current: ExtrinsicsDocument,
                session_poses: Mapping[str, np.ndarray], moved: Sequence[str], source: dict[str, Any],
                method: str = "paper", intrinsics: Mapping[str, Intrinsics] | None = None) -> Recalibration:
    """Solve the booth again from the last full session and tonight's parked captures.

    ``session_poses`` are the cameras' poses when the session was recorded (its own calibration):
    a camera whose target pose differs (moved tonight, or re-located on an earlier night) has its
    session observations carried into its new frame; a moved camera that cannot be re-located
    keeps only tonight's observations. Moved cameras are re-located on tonight's observations with
    the current depth corrections applied; the solve itself takes the observations as measured, as
    the pipeline does. ``method`` "global" refines the graph solution as the pipeline does
    (``intrinsics``: depth intrinsics per camera); carried points keep the pixels they were measured
    at, which the smooth depth field, a few pixels off, does not notice.
    """
    booth = recordings.booth
    transforms = current.transforms()
    stable = [s for s in booth.serials if s not in moved]
    target = dict(transforms)
    relocated = {}
    parked_now = corrected(parked, current, intrinsics or {})
    sigma = calibration_sigma(current)
    for serial in moved:
        pose = drift.relocate(serial, parked_now, transforms, stable, sigma)
        if pose is not None:
            relocated[serial] = target[serial] = pose
    carried = []
    for observation in session_observations:
        serial = observation.serial
        if serial in moved and serial not in relocated:
            continue  # its old observations describe a pose it no longer has
        if serial in target and serial in session_poses and not _unchanged(target[serial], session_poses[serial]):
            observation = carry_observation(observation, invert_transform(target[serial]) @ session_poses[serial])
        carried.append(observation)
    tonight = [dataclasses.replace(o, position=f"{NIGHTLY_PREFIX}-{o.position}") for o in parked]
    observations = carried + tonight
    result = calibrate_paper(observations, booth.rows, booth.reference, booth.depth_scale, GraphParams(), rejected)
    if method == GLOBAL_METHOD:
        result = refine(observations, result, booth, RefinementParams(), intrinsics or {}).result
    document = document_from_result(result, source, sensors=current.sensors())  # a camera's sensors stay its own
    views = calibration_views(observations, result, intrinsics or {})
    return Recalibration(document, relocated, tuple(s for s in moved if s not in relocated), views)


# --------------------------------------------------------------------------------------------
# The nightly job


def _observations(recordings: RecordingSet, workers: int, context: JobContext,
                  stage: str) -> tuple[list[CubeObservation], list[RejectedObservation], dict[str, Intrinsics]]:
    context.stage(stage)
    params = booth_feature_params(recordings.booth)
    outcomes = extract_observations(recordings, params, workers,
                                    lambda done, total: context.progress(stage, done, total))
    found = [o.result for o in outcomes if isinstance(o.result, CubeObservation)]
    rejected = [o.result for o in outcomes if isinstance(o.result, RejectedObservation)]
    return found, rejected, depth_intrinsics(outcomes)


def _scores(drifts: Mapping[str, CameraDrift]) -> dict[str, dict[str, float | None]]:
    return {serial: {"mm": d.mm, "deg": d.deg} for serial, d in drifts.items()}


def _drift_table(drifts: Mapping[str, CameraDrift]) -> list[dict[str, Any]]:
    return [drift_dict(d) for d in drifts.values()]


class NightlyHandler:
    """The ``nightly`` job: drift on tonight's captures, and a recalibration when a camera moved."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        params, config = spec.job.params, spec.config
        if spec.session_folder is None:
            raise JobRefusedError("the nightly job names no nightly session")
        publisher = Publisher(context.store, config.versions_dir)
        current = publisher.load(int(params["current_version"])).document
        tonight = open_recording_set(spec.session_folder)
        parked, _, parked_intrinsics = _observations(tonight, config.workers, context, "features (parked cube)")
        serials = list(tonight.booth.serials)
        drifts = measure_drift(corrected(parked, current, parked_intrinsics), current, serials)
        moved = moved_cameras(drifts, config.drift_threshold_mm, config.drift_threshold_deg)
        details: dict[str, Any] = {"drift": _drift_table(drifts), "moved": moved, "booth": serials,
                                   "thresholds": {"mm": config.drift_threshold_mm, "deg": config.drift_threshold_deg,
                                                  "significance": drift.DriftParams().significance}}
        if not any(d.measured for d in drifts.values()):
            raise JobRefusedError("no camera saw the parked cube together with two others: drift could not be measured")
        if not moved:
            return JobOutcome(None, {}, details)
        full = context.store.session(int(params["full_session_id"]))
        session_set = open_recording_set(config.sessions_dir / full.folder)
        observations, rejected, intrinsics = _observations(session_set, config.workers, context,
                                                           "features (last full session)")
        context.stage("solve")
        session_poses = publisher.load(int(params["session_version"])).document.transforms()
        source = {"session": full.id, "nightly_session": spec.job.session_id, "job": spec.job.id,
                  "positions": len(session_set.positions) + len(tonight.positions), "moved": moved}
        candidate = recalibrate(observations, rejected, parked, session_set, current, session_poses, moved, source,
                                spec.job.method, {**parked_intrinsics, **intrinsics})
        check_usable(candidate.document)
        after = measure_drift(corrected(parked, candidate.document, parked_intrinsics), candidate.document, serials)
        details.update(candidate_drift=_drift_table(after), relocated=sorted(candidate.relocated),
                       not_relocated=list(candidate.not_relocated),
                       scores={"current": _scores(drifts), "candidate": _scores(after)})
        return JobOutcome(candidate.document.model_dump_json(), {"nightly": details, **candidate.views}, details)

    def finish(self, job: JobRecord, outcome: JobOutcome, worker: Worker) -> None:
        slot = str(job.params.get("slot", ""))
        details = outcome.details
        if outcome.document_json is None:
            worst = max((d for d in details["drift"] if d["mm"] is not None), key=lambda d: d["mm"])
            reason = (f"no camera drifted significantly beyond {details['thresholds']['mm']:g} mm / "
                      f"{details['thresholds']['deg']:g} deg (largest: {worst['serial']} {_with_sigma(worst)})")
            worker.finish_without_version(job, {"action": "none", "reason": reason})
            _record_night(worker.store, slot, "succeeded", "none", reason, details, None)
            return
        document = ExtrinsicsDocument.model_validate_json(outcome.document_json)
        scores = details["scores"]
        verdict = quality_gate(document, details["booth"], worker.config.margins, _gate_scores(scores["candidate"]),
                               _gate_scores(scores["current"]))
        make_current, why = current_decision(True, worker.config.auto_publish, verdict)
        action = "recalibrated and published" if make_current else "recalibrated, not published"
        reason = f"moved: {', '.join(details['moved'])}; {why}"
        report = {**outcome.report, "job_id": job.id, "quality_gate": {"passed": verdict.passed,
                                                                       "reasons": list(verdict.reasons)},
                  "published": make_current, "publish_reason": why}
        version = worker.publish_for_job(job, document, verdict, make_current, reason, report, origin="nightly",
                                         outcome={"action": action})
        _record_night(worker.store, slot, "succeeded", action, reason, details, version)

    def ended(self, job: JobRecord, status: JobStatus, error: str | None, worker: Worker) -> None:
        slot = str(job.params.get("slot", ""))
        _record_night(worker.store, slot, str(status), "none", f"the nightly job {status}: {error}", {}, None)


def _with_sigma(camera: Mapping[str, Any]) -> str:
    """``0.31 +- 0.40 mm, 0.050 +- 0.060 deg (1.2 sigma)`` for one camera's drift record."""
    text = f"{camera['mm']:.2f} mm, {camera['deg']:.3f} deg"
    if camera.get("sigma_mm") is not None:
        text = (f"{camera['mm']:.2f} +- {camera['sigma_mm']:.2f} mm, {camera['deg']:.3f} +- "
                f"{camera['sigma_deg']:.3f} deg ({camera['significance']:.1f} sigma)")
    return text


def _gate_scores(scores: Mapping[str, Mapping[str, float | None]]) -> dict[str, CameraScore]:
    return {serial: CameraScore(value["mm"], value["deg"]) for serial, value in scores.items()}


def _record_night(store: Store, slot: str, status: str, action: str, reason: str, details: dict[str, Any],
                  version: int | None) -> None:
    if not slot:
        return
    store.update_night(slot, status=status, action=action, reason=reason, details=details, version=version,
                       finished_at=utc_now())
    logger.log(logging.WARNING if status == "failed" else logging.INFO, "nightly %s %s, %s: %s", slot, status,
               action, reason, extra={"slot": slot, "version": version})
    store.add_event("nightly", {"slot": slot, "status": status, "action": action, "reason": reason,
                                "version": version})


# --------------------------------------------------------------------------------------------
# Starting a night (in the process that owns the cameras)


def start_night(context: ServiceContext, slot: str) -> NightlyRunRecord | None:
    """Claim ``slot``, capture the parked cube and queue the nightly job; None if the slot was taken."""
    store = context.store
    if not store.claim_night(slot):
        return None
    store.add_event("nightly", {"slot": slot, "status": "running", "action": "capturing"})
    logger.info("nightly %s started: capturing the parked cube", slot, extra={"slot": slot})
    skip = _precondition(context)
    if skip is not None:
        _record_night(store, slot, "skipped", "none", skip, {}, None)
        return store.night(slot)
    session = context.desk.create_session("nightly", f"nightly {slot}")
    store.update_night(slot, session_id=session.id)
    errors = []
    for _ in range(context.settings.nightly_captures):
        try:
            context.desk.capture(session.id, context.settings.nightly_height)
        except (CameraError, ServiceError) as error:  # e.g. an operator capturing at night: recorded, not raised
            errors.append(str(error))
    if not store.positions(session.id):
        _record_night(store, slot, "failed", "none", "the parked cube could not be captured: " + "; ".join(errors),
                      {}, None)
        return store.night(slot)
    current, full = store.current(), store.latest_full_session()
    assert current is not None and full is not None  # checked by _precondition
    session_version = store.session_version(full.id)
    job = store.enqueue_job(JobKind.NIGHTLY, session.id, context.worker.config.method, {
        "slot": slot, "current_version": current.version, "full_session_id": full.id,
        "session_version": session_version.version if session_version else current.version,
        "capture_errors": errors,
    })
    store.add_event("job", {"job_id": job.id, "status": "queued", "kind": job.kind})
    context.worker.wake()
    return store.update_night(slot, job_id=job.id)


def _precondition(context: ServiceContext) -> str | None:
    if context.store.current() is None:
        return "no current calibration to check against; calibrate a full session first"
    if context.store.latest_full_session() is None:
        return "no full capture session with a calibration to recalibrate from"
    return None


def recalibrate_now(context: ServiceContext, now: datetime, schedule: CronSchedule | None) -> NightlyRunRecord | None:
    """``booth recalibrate``: tonight's slot if it is due (so a timer and the scheduler never both
    run), else a manual slot; runs the night to its end with the worker in burst mode."""
    slot = None
    if schedule is not None:
        due = due_slot(schedule, now, context.settings.nightly_grace_s)
        slot = slot_key(due) if due is not None else None
    record = start_night(context, slot or f"manual {now.isoformat(timespec='seconds')}")
    if record is None:
        return None
    context.worker.run_burst()
    return context.store.night(record.slot)


class NightlyScheduler:
    """Runs ``start(slot)`` once per cron slot, catching up a missed slot within the grace window."""

    def __init__(self, schedule: CronSchedule, grace_s: float, store: Store,
                 start: Callable[[str], object], clock: Callable[[], datetime] | None = None) -> None:
        self.schedule = schedule
        self.grace_s = grace_s
        self.store = store
        self.start = start
        self.clock = clock or local_now

    def tick(self) -> str | None:
        """Start the due slot if no process has run it yet; returns the slot started (or None)."""
        slot = due_slot(self.schedule, self.clock(), self.grace_s)
        if slot is None:
            return None
        key = slot_key(slot)
        return key if self.start(key) is not None else None

    def seconds_to_next(self) -> float:
        now = self.clock()
        return min(SCHEDULER_MAX_SLEEP_S, max(0.0, self.schedule.next(now).timestamp() - now.timestamp()))

    async def run(self, stop: asyncio.Event) -> None:
        """Tick now (catch-up) and at every slot until ``stop``; the night runs in a thread.

        A night that raises is logged and recorded by its row; the scheduler itself keeps going.
        """
        while not stop.is_set():
            try:
                await asyncio.to_thread(self.tick)
            except Exception:
                logger.exception("nightly run failed")
            try:
                await asyncio.wait_for(stop.wait(), timeout=self.seconds_to_next() + 1.0)
            except TimeoutError:
                continue
