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
