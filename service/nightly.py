"""Nightly re-check and recalibration, and the in-process scheduler that runs it once per night.

A night: capture the parked cube (``nightly_captures`` captures at ``nightly_height``) into a
nightly session, then a ``nightly`` job measures every camera's drift against the current
calibration: at each parked capture the camera's cube, mapped with the current extrinsics, is
compared with every other camera's (median over the others of the cube-centre distance in mm and
the rotation angle, modulo the cube's symmetries, in deg), so one bumped camera stands out while
the others agree. No camera over ``drift_threshold_mm`` / ``_deg``: nothing changes. Otherwise the
booth is recalibrated from the last full session together with tonight's captures: each drifted
camera is first re-located on the parked cube against the cameras that did not move (symmetry
resolved by its current pose), its old observations are carried into its new frame by that rigid
motion, and the whole booth is solved again. The candidate is published only when the quality
gate passes: every booth camera solved, and no camera disagreeing with the others on tonight's
captures more than under the current calibration, beyond the margins. Whatever happens, the run
is recorded (action, reason, per-camera drift) and the current version stays valid.

The scheduler evaluates a 5-field cron expression in local time; a night is claimed by inserting
its slot into ``nightly_runs``, so it runs exactly once across restarts and processes; a slot
missed while the service was down is caught up when it starts within ``nightly_grace_s``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import date, datetime, time, timedelta
from typing import TYPE_CHECKING, Any

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.cube_symmetry import nearest_symmetry, resolve_labelling, symmetry_transforms
from calibration.depth_model import DepthCorrection, correct_observations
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
MIN_OTHERS = 2  # a camera's drift needs at least this many other cameras on the same parked capture
UNCHANGED_MM = 0.01  # a pose this close to the session's needs no correction of its old observations
UNCHANGED_DEG = 0.001
SCHEDULER_MAX_SLEEP_S = 60.0  # the scheduler re-reads the clock at least this often (clock changes, DST)
CRON_SEARCH_DAYS = 400  # a cron expression that matches no day in this long is an error
GLOBAL_METHOD = "global"  # the pipeline's refined method; anything else re-solves with the paper's graph
NIGHTLY_PREFIX = "night"  # tonight's positions are renamed night-<name> beside the session's
CRON_FIELDS = (("minute", 0, 59), ("hour", 0, 23), ("day of month", 1, 31), ("month", 1, 12), ("day of week", 0, 7))


class CronError(ServiceError, ValueError):
    """Raised when a cron expression is malformed; names the field (a ValueError for the settings)."""


# --------------------------------------------------------------------------------------------
# Cron


@dataclass(frozen=True, slots=True)
class CronSchedule:
    """A parsed 5-field cron expression (minute hour day-of-month month day-of-week), local time."""

    minutes: frozenset[int]
    hours: frozenset[int]
    days: frozenset[int]
    months: frozenset[int]
    weekdays: frozenset[int]  # 0 = Sunday
    any_day: bool
    any_weekday: bool

    def matches_day(self, day: date) -> bool:
        if day.month not in self.months:
            return False
        weekday = (day.weekday() + 1) % 7
        if self.any_day or self.any_weekday:
            return (self.any_day or day.day in self.days) and (self.any_weekday or weekday in self.weekdays)
        return day.day in self.days or weekday in self.weekdays  # cron: either restriction matches

    def times(self) -> list[time]:
        return sorted(time(hour, minute) for hour in self.hours for minute in self.minutes)

    def previous(self, now: datetime) -> datetime:
        """The latest slot at or before ``now`` (aware, local time)."""
        for offset in range(CRON_SEARCH_DAYS):
            day = now.date() - timedelta(days=offset)
            if not self.matches_day(day):
                continue
            for slot_time in reversed(self.times()):
                slot = datetime.combine(day, slot_time, tzinfo=now.tzinfo)
                if slot <= now:
                    return slot
        raise CronError("the cron expression matches no time in the last 400 days")

    def next(self, now: datetime) -> datetime:
        """The first slot after ``now``."""
        for offset in range(CRON_SEARCH_DAYS):
            day = now.date() + timedelta(days=offset)
            if not self.matches_day(day):
                continue
            for slot_time in self.times():
                slot = datetime.combine(day, slot_time, tzinfo=now.tzinfo)
                if slot > now:
                    return slot
        raise CronError("the cron expression matches no time in the next 400 days")


def _field_values(text: str, name: str, low: int, high: int) -> frozenset[int]:
    values: set[int] = set()
    for part in text.split(","):
        body, _, step_text = part.partition("/")
        try:
            step = int(step_text) if step_text else 1
            if body == "*":
                start, end = low, high
            elif "-" in body:
                start, end = (int(v) for v in body.split("-", 1))
            else:
                start = end = int(body)
        except ValueError as error:
            raise CronError(f"cron {name} field {text!r}: not a number, range, list or step") from error
        if step < 1 or not low <= start <= end <= high:
            raise CronError(f"cron {name} field {text!r}: values must lie in {low}-{high}")
        values.update(range(start, end + 1, step))
    return frozenset(values)


def parse_cron(expression: str) -> CronSchedule:
    """Parse ``minute hour day-of-month month day-of-week`` (``*``, lists, ranges, ``/step``)."""
    parts = expression.split()
    if len(parts) != len(CRON_FIELDS):
        raise CronError(f"cron {expression!r}: needs 5 fields (minute hour day-of-month month day-of-week)")
    minutes, hours, days, months, weekdays = (
        _field_values(text, name, low, high) for text, (name, low, high) in zip(parts, CRON_FIELDS, strict=True)
    )
    return CronSchedule(minutes, hours, days, months, frozenset(d % 7 for d in weekdays),
                        any_day=parts[2] == "*", any_weekday=parts[4] == "*")


def slot_key(slot: datetime) -> str:
    """The key a night is claimed by: its scheduled local time, to the minute, with the UTC offset."""
    return slot.isoformat(timespec="minutes")


def due_slot(schedule: CronSchedule, now: datetime, grace_s: float) -> datetime | None:
    """The slot to run now: the latest one at or before ``now`` if it is at most ``grace_s`` old."""
    slot = schedule.previous(now)
    return slot if (now - slot).total_seconds() <= grace_s else None


# --------------------------------------------------------------------------------------------
# Drift


@dataclass(frozen=True, slots=True)
class CameraDrift:
    """One camera on tonight's captures under one calibration: its disagreement with the others.

    ``mm`` / ``deg``: mean over the parked captures of the median (over the other cameras) cube
    centre distance / rotation angle; None when it was not measured, and ``note`` says why.
    """

    serial: str
    mm: float | None
    deg: float | None
    captures: int
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"serial": self.serial, "mm": self.mm, "deg": self.deg, "captures": self.captures, "note": self.note}


def _pairwise_disagreement(poses: Mapping[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    serials = list(poses)
    stacked = np.array([poses[s] for s in serials])
    centres = stacked[:, :3, 3]
    distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1) * M_TO_MM
    relative = np.einsum("aji,bjk->abik", stacked[:, :3, :3], stacked[:, :3, :3])  # R_a^T R_b
    _, angles = nearest_symmetry(relative)
    disagreement = {}
    for index, serial in enumerate(serials):
        others = [j for j in range(len(serials)) if j != index]
        disagreement[serial] = (float(np.median(distances[index, others])),
                                float(np.degrees(np.median(angles[index, others]))))
    return disagreement


def measure_drift(observations: Sequence[CubeObservation], transforms: Mapping[str, np.ndarray],
                  serials: Sequence[str]) -> dict[str, CameraDrift]:
    """Every booth camera's disagreement with the others on the parked captures under ``transforms``."""
    by_position: dict[str, dict[str, np.ndarray]] = {}
    for observation in observations:
        if observation.serial in transforms:
            by_position.setdefault(observation.position, {})[observation.serial] = (
                transforms[observation.serial] @ observation.camera_from_cube
            )
    values: dict[str, list[tuple[float, float]]] = {serial: [] for serial in serials}
    for poses in by_position.values():
        if len(poses) > MIN_OTHERS:
            for serial, value in _pairwise_disagreement(poses).items():
                values.setdefault(serial, []).append(value)
    drift = {}
    for serial in serials:
        measured = values.get(serial, [])
        if not measured:
            note = "not calibrated" if serial not in transforms else "did not see the parked cube with 3 faces"
            drift[serial] = CameraDrift(serial, None, None, 0, note)
            continue
        mm, deg = np.mean(measured, axis=0)
        drift[serial] = CameraDrift(serial, float(mm), float(deg), len(measured))
    return drift


def drifted(drift: Mapping[str, CameraDrift], threshold_mm: float, threshold_deg: float) -> list[str]:
    """Cameras whose drift exceeds either threshold, in the given order."""
    return [s for s, d in drift.items() if d.mm is not None and (d.mm > threshold_mm or (d.deg or 0) > threshold_deg)]


# --------------------------------------------------------------------------------------------
# Relocation and recalibration


def _mean_pose(poses: np.ndarray) -> np.ndarray:
    """Chordal mean (4, 4) of poses (N, 4, 4) already in one cube labelling."""
    u, _, vt = np.linalg.svd(poses[:, :3, :3].sum(axis=0))
    rotation = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    mean = np.eye(4)
    mean[:3, :3], mean[:3, 3] = rotation, poses[:, :3, 3].mean(axis=0)
    return mean


def relocate(serial: str, observations: Sequence[CubeObservation], transforms: Mapping[str, np.ndarray],
             stable: Sequence[str]) -> np.ndarray | None:
    """The new ``T_reference_from_camera`` of a moved camera from the parked captures, or None.

    At each capture the stable cameras' cubes (current extrinsics) are averaged; the moved camera
    must see that cube: of the 24 symmetric answers the one nearest its current pose is taken.
    """
    estimates = []
    for position in sorted({o.position for o in observations if o.serial == serial}):
        here = {o.serial: o for o in observations if o.position == position}
        anchors = [s for s in stable if s in here and s in transforms]
        if len(anchors) < MIN_OTHERS:
            continue
        poses = np.array([transforms[s] @ here[s].camera_from_cube for s in anchors])
        labels = resolve_labelling(poses)
        cube = _mean_pose(poses @ symmetry_transforms()[labels])
        candidates = cube @ symmetry_transforms() @ invert_transform(here[serial].camera_from_cube)
        angles = [rotation_angle_deg(transforms[serial], candidate) for candidate in candidates]
        estimates.append(candidates[int(np.argmin(angles))])
    return _mean_pose(np.array(estimates)) if estimates else None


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
    for serial in moved:
        pose = relocate(serial, parked_now, transforms, stable)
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
    document = document_from_result(result, source)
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


def _scores(drift: Mapping[str, CameraDrift]) -> dict[str, dict[str, float | None]]:
    return {serial: {"mm": d.mm, "deg": d.deg} for serial, d in drift.items()}


def _drift_table(drift: Mapping[str, CameraDrift]) -> list[dict[str, Any]]:
    return [d.as_dict() for d in drift.values()]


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
        drift = measure_drift(corrected(parked, current, parked_intrinsics), current.transforms(), serials)
        moved = drifted(drift, config.drift_threshold_mm, config.drift_threshold_deg)
        details: dict[str, Any] = {"drift": _drift_table(drift), "moved": moved, "booth": serials,
                                   "thresholds": {"mm": config.drift_threshold_mm, "deg": config.drift_threshold_deg}}
        if not any(d.mm is not None for d in drift.values()):
            raise JobRefusedError("no camera saw the parked cube with 3 faces: drift could not be measured")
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
        after = measure_drift(corrected(parked, candidate.document, parked_intrinsics),
                              candidate.document.transforms(), serials)
        details.update(candidate_drift=_drift_table(after), relocated=sorted(candidate.relocated),
                       not_relocated=list(candidate.not_relocated),
                       scores={"current": _scores(drift), "candidate": _scores(after)})
        return JobOutcome(candidate.document.model_dump_json(), {"nightly": details, **candidate.views}, details)

    def finish(self, job: JobRecord, outcome: JobOutcome, worker: Worker) -> None:
        slot = str(job.params.get("slot", ""))
        details = outcome.details
        if outcome.document_json is None:
            worst = max((d for d in details["drift"] if d["mm"] is not None), key=lambda d: d["mm"])
            reason = (f"no camera drifted beyond {details['thresholds']['mm']:g} mm / "
                      f"{details['thresholds']['deg']:g} deg (largest: {worst['serial']} {worst['mm']:.2f} mm, "
                      f"{worst['deg']:.3f} deg)")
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


def _gate_scores(scores: Mapping[str, Mapping[str, float | None]]) -> dict[str, CameraScore]:
    return {serial: CameraScore(value["mm"], value["deg"]) for serial, value in scores.items()}


def _record_night(store: Store, slot: str, status: str, action: str, reason: str, details: dict[str, Any],
                  version: int | None) -> None:
    if not slot:
        return
    store.update_night(slot, status=status, action=action, reason=reason, details=details, version=version,
                       finished_at=utc_now())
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
        self.clock = clock or (lambda: datetime.now().astimezone())

    def tick(self) -> str | None:
        """Start the due slot if no process has run it yet; returns the slot started (or None)."""
        slot = due_slot(self.schedule, self.clock(), self.grace_s)
        if slot is None:
            return None
        key = slot_key(slot)
        return key if self.start(key) is not None else None

    def seconds_to_next(self) -> float:
        now = self.clock()
        return min(SCHEDULER_MAX_SLEEP_S, max(0.0, (self.schedule.next(now) - now).total_seconds()))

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
