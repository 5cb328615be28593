"""Errors raised by the calibration core."""

from __future__ import annotations


class CalibrationError(Exception):
    """Raised when inputs to a calibration stage are malformed (wrong shape, dtype or value)."""
