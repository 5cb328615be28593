"""The service's own errors (beyond the store's, the auth's and the layers' below): what a capture
or a preview can refuse with. ``service/problems.py`` maps each to its HTTP status and problem type."""

from __future__ import annotations

from service.store import ConflictError, NotFoundError, ServiceError


class CaptureBusyError(ConflictError):
    """Raised when a capture is requested while another capture is running; names it."""


class CaptureFailedError(ServiceError):
    """Raised when a capture could not start or no camera delivered frames; says why, per camera."""


class IdempotencyMismatchError(ServiceError):
    """Raised when an Idempotency-Key is reused with a different request body."""


class NoFrameError(NotFoundError):
    """Raised when a preview is asked of a simulated camera that has not been captured yet."""
