"""Versioned extrinsics: immutable version files, one atomic "current" pointer, the quality gate.

Publishing a version: inside one write transaction the number is allocated, the document (and its
report and the report's views) is written to a temp file, fsynced, renamed and the folder fsynced,
and only then the database commit records the version and, when it should, moves "current". A
failure anywhere rolls the transaction back and removes the new files, so the previous version
stays current and no reader ever sees a half-published version. Rollback is activating an older
version.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.transforms import invert_transform, rotation_angle_deg, translation_distance_m
from service.exports import write_text_atomically
from service.extrinsics_document import ExtrinsicsDocument, dump_extrinsics, to_calibmarker
from service.store import NotFoundError, Store, StoreError, VersionRecord

VERSION_FILE = "extrinsics-v{version:06d}.json"
REPORT_FILE = "report-v{version:06d}.json"
# Report parts stored in files of their own (compact JSON, hashed in the report's "views"): the result
# view's data (service/calibration_views.py), large (the cloud ~0.75 MB) and served as stored.
RESIDUALS_VIEW, CLOUD_VIEW = "residuals", "cloud"
VIEWS = {RESIDUALS_VIEW: "point-to-model distance histograms", CLOUD_VIEW: "merged cloud"}
VIEW_FILE = "{key}-v{version:06d}.json"
M_TO_MM = 1000.0
FAILED_VERDICT = "failed"  # the global method's verdict for a camera its held-out positions contradict
ETAG_HEX_CHARS = 32  # 128 bits of the content hash name a version's bytes
CACHED_VERSIONS = 64  # parsed version files kept in memory (they never change)

Writer = Callable[[Path, str], None]
CommitHook = Callable[[sqlite3.Connection, int], None]


class PublishError(StoreError):
    """Raised when a version cannot be written or a stored version file does not match its record."""


@dataclass(frozen=True, slots=True)
class GateMargins:
    """How much worse than the current calibration a camera may be and still pass (mm, deg)."""

    mm: float
    deg: float


@dataclass(frozen=True, slots=True)
class CameraScore:
    """One camera's error by some measure (residuals, or disagreement on fresh captures), mm and deg."""

    mm: float | None
    deg: float | None


@dataclass(frozen=True, slots=True)
class GateVerdict:
    """Whether a candidate calibration may replace the current one, and every reason it may not."""

    passed: bool
    reasons: tuple[str, ...]


def residual_scores(document: ExtrinsicsDocument) -> dict[str, CameraScore]:
    """Each calibrated camera's solve residuals as gate scores."""
    return {c.serial: CameraScore(c.residual_mm, c.residual_deg) for c in document.cameras}


def heldout_scores(document: ExtrinsicsDocument) -> dict[str, CameraScore]:
    """Each calibrated camera's error on held-out positions (the global method's) as gate scores."""
    return {c.serial: CameraScore(c.heldout_mm, c.heldout_deg) for c in document.cameras}


def comparable_scores(candidate: ExtrinsicsDocument, current: ExtrinsicsDocument | None
                      ) -> tuple[dict[str, CameraScore], dict[str, CameraScore] | None]:
    """The same measure for both: held-out errors when every camera of both has them, else residuals."""
    if current is None:
        return residual_scores(candidate), None
    both = [*candidate.cameras, *current.cameras]
    if all(c.heldout_mm is not None and c.heldout_deg is not None for c in both):
        return heldout_scores(candidate), heldout_scores(current)
    return residual_scores(candidate), residual_scores(current)


def _worse(name: str, candidate: float | None, current: float | None, margin: float, unit: str) -> str | None:
    if candidate is None or current is None or candidate <= current + margin:
        return None
    return f"{name}: {candidate:.2f} {unit} against {current:.2f} {unit} now (margin {margin:g} {unit})"


def quality_gate(candidate: ExtrinsicsDocument, booth_serials: Sequence[str], margins: GateMargins,
                 candidate_scores: dict[str, CameraScore],
                 current_scores: dict[str, CameraScore] | None) -> GateVerdict:
    """Every booth camera calibrated and none failed its verdict, and none worse than in the current
    calibration beyond the margins.

    ``*_scores`` are per-camera errors by one measure; a camera is compared where both have a value.
    Without a current calibration only the first rule applies.
    """
    solved = {camera.serial for camera in candidate.cameras}
    reasons = [f"camera {serial} is not calibrated" for serial in booth_serials if serial not in solved]
    reasons += [f"camera {c.serial}: verdict {c.verdict}: {c.verdict_reason}" for c in candidate.cameras
                if c.verdict == FAILED_VERDICT]
    for serial, score in sorted(candidate_scores.items()):
        now = (current_scores or {}).get(serial)
        if now is None:
            continue
        for problem in (_worse(f"camera {serial}", score.mm, now.mm, margins.mm, "mm"),
                        _worse(f"camera {serial}", score.deg, now.deg, margins.deg, "deg")):
            if problem:
                reasons.append(problem)
    return GateVerdict(not reasons, tuple(reasons))


def current_decision(has_current: bool, auto_publish: bool, verdict: GateVerdict) -> tuple[bool, str]:
    """Whether a new version becomes current, and why (the first always does)."""
    if not has_current:
        return True, "first calibration"
    if not verdict.passed:
        return False, "kept the current version: " + "; ".join(verdict.reasons)
    if not auto_publish:
        return False, "passed the quality gate; auto_publish is off, activate it to publish"
    return True, "passed the quality gate"


@dataclass(frozen=True, slots=True, eq=False)
class PublishedVersion:
    """A stored version: its record, the exact file text, its ETag and the parsed document."""

    record: VersionRecord
    text: str
    etag: str
    document: ExtrinsicsDocument

    def calibmarker(self) -> str:
        return to_calibmarker(self.document)


@dataclass(frozen=True, slots=True)
class StoredView:
    """One stored view of a version: its JSON text and strong ETag (a version's data never change)."""

    text: str
    etag: str


@dataclass(frozen=True, slots=True)
class CameraChange:
    """How far one camera moved between two versions (mm, deg)."""

    serial: str
    translation_mm: float
    rotation_deg: float


@dataclass(frozen=True, slots=True)
class VersionDiff:
    a: int
    b: int
    cameras: tuple[CameraChange, ...]
    only_in_a: tuple[str, ...]
    only_in_b: tuple[str, ...]


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _in_reference(document: ExtrinsicsDocument, reference: str) -> dict[str, np.ndarray]:
    transforms = document.transforms()
    if reference == document.reference_camera or reference not in transforms:
        return transforms
    base = invert_transform(transforms[reference])
    return {serial: base @ pose for serial, pose in transforms.items()}


def diff_documents(a: PublishedVersion, b: PublishedVersion) -> VersionDiff:
    """Per-camera change from version ``a`` to ``b``, both in ``a``'s reference camera's frame."""
    reference = a.document.reference_camera
    poses_a, poses_b = _in_reference(a.document, reference), _in_reference(b.document, reference)
    changes = tuple(
        CameraChange(serial, translation_distance_m(poses_a[serial], poses_b[serial]) * M_TO_MM,
                     rotation_angle_deg(poses_a[serial], poses_b[serial]))
        for serial in poses_a if serial in poses_b
    )
    return VersionDiff(
        a.record.version, b.record.version, changes,
        tuple(s for s in poses_a if s not in poses_b), tuple(s for s in poses_b if s not in poses_a),
    )


class Publisher:
    """Stores versions under ``versions_dir`` and moves "current" in ``store``."""

    def __init__(self, store: Store, versions_dir: Path, writer: Writer = write_text_atomically) -> None:
        self.store = store
        self.versions_dir = Path(versions_dir)
        self._write = writer
        self._cache: dict[int, PublishedVersion] = {}
        self._cache_lock = threading.Lock()

    def publish(self, document: ExtrinsicsDocument, *, origin: str, verdict: GateVerdict, make_current: bool,
                reason: str, report: dict[str, Any] | None = None, job_id: int | None = None,
                session_id: int | None = None, on_commit: CommitHook | None = None) -> VersionRecord:
        """Store ``document`` as the next version; ``on_commit`` runs inside the transaction (may veto).

        ``report`` entries named in ``VIEWS`` go to files of their own (see :meth:`view`).
        """
        self.versions_dir.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        try:
            with self.store.transaction() as connection:
                version = self.store.next_version(connection)
                record = self._write_files(document, version, report, origin, verdict, job_id, session_id, written)
                self.store.insert_version(connection, record)
                if make_current:
                    self.store.set_current(connection, version, reason)
                if on_commit is not None:
                    on_commit(connection, version)
                self.store.add_event("version", {"version": version, "current": make_current, "reason": reason,
                                                 "origin": origin, "gate": list(verdict.reasons)}, connection)
        except BaseException:
            for path in written:  # never committed: nothing refers to these files
                path.unlink(missing_ok=True)
            raise
        return record

    def sweep_temp_files(self) -> list[Path]:
        """Start-up: remove the hidden temp files publishes cut off by a crash left (a temp file is
        never referenced: only renamed files are); returns them."""
        stray = sorted(self.versions_dir.glob(".*")) if self.versions_dir.is_dir() else []
        for path in stray:
            path.unlink(missing_ok=True)
        return stray

    def _write_files(self, document: ExtrinsicsDocument, version: int, report: dict[str, Any] | None, origin: str,
                     verdict: GateVerdict, job_id: int | None, session_id: int | None,
                     written: list[Path]) -> VersionRecord:
        text = dump_extrinsics(document.model_copy(update={"version": version}))
        path = self.versions_dir / VERSION_FILE.format(version=version)
        report_path = self.versions_dir / REPORT_FILE.format(version=version)
        try:
            if report is not None:
                views = self._write_views(report, version, written)
                report = {**{k: v for k, v in report.items() if k not in VIEWS}, "views": views}
                written.append(report_path)
                self._write(report_path, json.dumps({"version": version, **report}, indent=1) + "\n")
            written.append(path)
            self._write(path, text)
        except OSError as error:
            raise PublishError(f"{path}: could not write version {version}: {error}") from error
        return VersionRecord(
            version=version, created_at=document.created_at, method=document.method, file=path.name,
            sha256=_digest(text), report_file=report_path.name if report is not None else "", job_id=job_id,
            session_id=session_id, origin=origin, gate_passed=verdict.passed, gate_reasons=verdict.reasons,
        )

    def _write_views(self, report: dict[str, Any], version: int, written: list[Path]) -> dict[str, dict[str, str]]:
        """Write the report's views, each to its file; their file names and hashes."""
        stored = {}
        for key in VIEWS:
            if key not in report:
                continue
            text = json.dumps(report[key], separators=(",", ":"))
            path = self.versions_dir / VIEW_FILE.format(key=key, version=version)
            written.append(path)
            self._write(path, text)
            stored[key] = {"file": path.name, "sha256": _digest(text)}
        return stored

    def view(self, version: int, key: str) -> StoredView:
        """View ``key`` (one of ``VIEWS``) of a stored version, checked against its hash.

        NotFoundError for an unknown version and for one stored without the view (before views
        existed, or made by a job that has no observations of its own to show).
        """
        record = self.store.version(version)
        entry = (self.report(version).get("views") or {}).get(key) if record.report_file else None
        if entry is None:
            raise NotFoundError(f"calibration version {version} has no {VIEWS[key]}: it predates them "
                                "(or was not made by a calibration job)")
        path = self.versions_dir / entry["file"]
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as error:
            raise PublishError(f"{path}: the {key} of version {version} cannot be read: {error}") from error
        if _digest(text) != entry["sha256"]:
            raise PublishError(f"{path}: the {key} of version {version} does not match its recorded SHA-256")
        return StoredView(text, f'"{entry["sha256"][:ETAG_HEX_CHARS]}"')

    def load(self, version: int) -> PublishedVersion:
        """A stored version, checked against its recorded hash (cached: files never change)."""
        with self._cache_lock:
            cached = self._cache.get(version)
        if cached is not None:
            return cached
        record = self.store.version(version)
        path = self.versions_dir / record.file
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as error:
            raise PublishError(f"{path}: version {version} cannot be read: {error}") from error
        if _digest(text) != record.sha256:
            raise PublishError(f"{path}: version {version} does not match its recorded SHA-256")
        loaded = PublishedVersion(record, text, f'"{record.sha256[:ETAG_HEX_CHARS]}"',
                                  ExtrinsicsDocument.model_validate_json(text))
        with self._cache_lock:
            if len(self._cache) >= CACHED_VERSIONS:
                self._cache.pop(next(iter(self._cache)))
            self._cache[version] = loaded
        return loaded

    def current(self) -> PublishedVersion | None:
        pointer = self.store.current()
        return None if pointer is None else self.load(pointer.version)

    def report(self, version: int) -> dict[str, Any]:
        record = self.store.version(version)
        if not record.report_file:
            raise NotFoundError(f"calibration version {version} has no report")
        path = self.versions_dir / record.report_file
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as error:
            raise PublishError(f"{path}: the report of version {version} cannot be read: {error}") from error

    def activate(self, version: int, reason: str) -> VersionRecord:
        """Make an existing, intact version current (rollback); the file is verified first."""
        self.load(version)
        with self.store.transaction() as connection:
            record = self.store.version(version)
            self.store.set_current(connection, version, reason)
            self.store.add_event("version", {"version": version, "current": True, "reason": reason,
                                             "origin": "activate"}, connection)
        return record
