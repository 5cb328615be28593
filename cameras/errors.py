"""Errors raised by the camera layer."""

from __future__ import annotations


class CameraError(Exception):
    """Base of the camera layer's errors."""


class RecordingError(CameraError):
    """Raised when a recording file cannot be read or written; the message names the file."""


class ScenarioError(CameraError):
    """Raised when a virtual-booth scenario is unknown or one of its fields is invalid (named)."""


class BoothConfigError(CameraError):
    """Raised when booth.toml is missing, malformed or has an invalid or unknown key (named)."""


class HeightUnavailableError(CameraError):
    """Raised when a simulated booth (recordings, virtual) cannot serve a cube height: it holds no
    capture of it, or has served every one; ``height`` names it (1 is h01)."""

    def __init__(self, height: int, message: str) -> None:
        super().__init__(height, message)
        self.height = height
        self.message = message

    def __str__(self) -> str:
        return self.message


class CameraDeviceError(CameraError):
    """Raised (or reported in a capture's results) when one named camera fails; ``serial`` names it.

    The arguments are kept as ``(serial, message)`` so the error pickles across the camera process.
    """

    def __init__(self, serial: str, message: str) -> None:
        super().__init__(serial, message)
        self.serial = serial
        self.message = message

    def __str__(self) -> str:
        return f"camera {self.serial}: {self.message}"


class CameraUnavailableError(CameraDeviceError):
    """Raised when a camera is not connected: missing from the booth, unplugged, busy or not yet back."""


class FrameTimeoutError(CameraDeviceError):
    """Raised when a connected camera delivers no frame within the frame timeout."""


class CameraConfigError(CameraDeviceError):
    """Raised when a camera refuses the stream profile or an option (resolution, preset, sync mode)."""


class CameraProcessError(CameraDeviceError):
    """Raised when the supervised camera process crashed or hung while serving this camera (it is restarted)."""


class CaptureError(CameraError):
    """Raised by a capture after every frame that could be written was written, when cameras failed.

    ``failures`` maps each failed camera's serial to its error; ``result`` is what the capture did
    write (the capture manager's summary of the position), or None.
    """

    def __init__(self, message: str, failures: dict[str, Exception], result: object = None) -> None:
        super().__init__(message, failures, result)
        self.message = message
        self.failures = dict(failures)
        self.result = result

    def __str__(self) -> str:
        details = "; ".join(
            f"camera {serial}: {error.message if isinstance(error, CameraDeviceError) else error}"
            for serial, error in sorted(self.failures.items())
        )
        return f"{self.message}: {details}" if details else self.message
