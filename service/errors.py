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


class PreviewBusyError(ServiceError):
    """Raised when a live preview cannot use the cameras now (a capture, or another camera's preview,
    is running) and the camera has no earlier frame to show; ``retry_after_s`` says when to ask again."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
