"""The kinds of error the API answers with: each an RFC 9457 problem ``type``, stable and documented.

A type is the URI reference ``/problems/<slug>``, resolved against the service's own address and
served there as a short page (``GET /problems/<slug>``), so it is readable on an offline booth PC
and never changes with the host name. Clients branch on ``type`` (or the status), never on the
``detail`` text, which names the session, camera or file and may be reworded. Errors of HTTP
itself (an unknown path, a wrong method) keep ``about:blank``: they mean no more than their status.
"""

from __future__ import annotations

from dataclasses import dataclass

PROBLEMS_PATH = "/problems"
BLANK = "about:blank"


@dataclass(frozen=True, slots=True)
class ProblemType:
    """One kind of error: its ``slug`` (the URI's last part), status, title and what it means."""

    slug: str
    status: int
    title: str
    meaning: str

    @property
    def uri(self) -> str:
        return f"{PROBLEMS_PATH}/{self.slug}"


UNAUTHENTICATED = ProblemType(
    "unauthenticated", 401, "Authentication required",
    "The request has no `Authorization: Bearer <token>` header, or its token is unknown or revoked. Create a "
    "token with `booth token create --role reader|operator|admin`.")
FORBIDDEN = ProblemType(
    "forbidden", 403, "Role not allowed",
    "The token is valid but its role may not do this (reader: read extrinsics and metrics; operator: capture, "
    "calibrate, activate; admin: manage tokens).")
CROSS_ORIGIN = ProblemType(
    "cross-origin", 403, "Foreign origin",
    "A state-changing request came from a web page of another origin. List trusted origins in the "
    "`cors_origins` setting.")
BAD_HOST = ProblemType(
    "bad-host", 400, "Unknown host",
    "A state-changing request named a Host this service does not answer to. List the booth PC's names in the "
    "`allowed_hosts` setting.")
NOT_FOUND = ProblemType(
    "not-found", 404, "Not found",
    "No such session, job, calibration version, camera or token (the detail names it).")
CONFLICT = ProblemType(
    "conflict", 409, "Conflicts with the current state",
    "The request conflicts with what is done or running: a finished job, a nightly run that already exists, a "
    "session without captures to calibrate.")
CAPTURE_BUSY = ProblemType(
    "capture-busy", 409, "Capture in progress",
    "Another capture is running (the detail names it). Try again when it has finished; nothing was captured.")
HEIGHT_UNAVAILABLE = ProblemType(
    "height-unavailable", 409, "Height not available",
    "A recorded or virtual booth has no capture of this cube height, or has served every capture of it. "
    "`GET /api/booth` lists the heights it serves.")
IDEMPOTENCY_MISMATCH = ProblemType(
    "idempotency-mismatch", 422, "Idempotency-Key reused",
    "The Idempotency-Key was first used for a different request body. Use a new key for a new request.")
UNKNOWN_METHOD = ProblemType(
    "unknown-method", 422, "Unknown calibration method",
    "The calibration method is not one the service offers (the detail lists them).")
INVALID_REQUEST = ProblemType(
    "invalid-request", 422, "Invalid request",
    "A path, query, header or body field is malformed; `errors` lists each one with its location.")
BODY_TOO_LARGE = ProblemType(
    "body-too-large", 413, "Request body too large",
    "The request body is larger than the `max_body_bytes` setting allows.")
CAPTURE_FAILED = ProblemType(
    "capture-failed", 503, "Capture failed",
    "The capture could not start, or no camera delivered frames (the detail says why, per camera). Check the "
    "cameras on the booth page and capture again.")
CAMERA_UNAVAILABLE = ProblemType(
    "camera-unavailable", 503, "Cameras unavailable",
    "The camera layer failed (the camera process is down or restarting, or the booth is closed). It recovers by "
    "itself; `GET /api/cameras` shows each camera's state.")
INSUFFICIENT_STORAGE = ProblemType(
    "insufficient-storage", 507, "Insufficient storage",
    "The data folder's disk has too little free space for the capture (`folder`, `free_bytes`, `needed_bytes`), "
    "or a write ran out of space and the capture was removed whole. Free space, or lower `min_free_bytes`.")
PUBLISH_FAILED = ProblemType(
    "publish-failed", 500, "Calibration file unusable",
    "A calibration version's file could not be written or read, or does not match its recorded SHA-256. The "
    "current calibration stays as it was; restore the version from a backup.")
STORAGE_ERROR = ProblemType(
    "storage-error", 500, "Database error",
    "The service's database could not be read or written. Check the data folder's disk and permissions.")

PROBLEM_TYPES: tuple[ProblemType, ...] = (
    UNAUTHENTICATED, FORBIDDEN, CROSS_ORIGIN, BAD_HOST, NOT_FOUND, CONFLICT, CAPTURE_BUSY, HEIGHT_UNAVAILABLE,
    IDEMPOTENCY_MISMATCH, UNKNOWN_METHOD, INVALID_REQUEST, BODY_TOO_LARGE, CAPTURE_FAILED,
    CAMERA_UNAVAILABLE, INSUFFICIENT_STORAGE, PUBLISH_FAILED, STORAGE_ERROR,
)
BY_SLUG = {problem.slug: problem for problem in PROBLEM_TYPES}


def types_for_status(status: int) -> tuple[ProblemType, ...]:
    return tuple(problem for problem in PROBLEM_TYPES if problem.status == status)
