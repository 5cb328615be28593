"""Logging: one JSON object per line (or plain text for a terminal), never a camera preview.

Every record carries ``timestamp`` (UTC, ISO 8601), ``level``, ``logger`` and ``message``, and the
fields that say what it is about when the code logging it knows: ``job_id`` (set for everything a
job's process logs, and passed by the worker), ``serial`` (a camera: captures, camera-process
restarts, resets), ``session_id``, ``position``, ``slot`` (a nightly run). Code that logs about a
camera passes ``extra={"serial": serial}`` or starts its message "camera %s: " with the serial (the
camera layer's convention, in the camera process too: its records are relayed with their serial);
those attributes become JSON fields. The access log
never holds a preview request (previews show the inside of the booth), and nothing logs images.
"""

from __future__ import annotations

import contextlib
import logging
import logging.config
from collections.abc import Iterator
from contextvars import ContextVar
from enum import StrEnum
from typing import Any

from pythonjsonlogger.core import RESERVED_ATTRS

from cameras.live.server import record_serial

PREVIEW_PATH_MARK = "/preview"  # the access-log path of GET /api/cameras/{serial}/preview
JOB_ID: ContextVar[int | None] = ContextVar("job_id", default=None)
UVICORN_EXTRAS = ("color_message",)  # uvicorn's coloured copy of the message: noise in JSON


class LogFormat(StrEnum):
    JSON = "json"
    TEXT = "text"


class PreviewAccessFilter(logging.Filter):
    """Keeps camera-preview requests out of the access log: previews show the inside of the booth."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(isinstance(arg, str) and PREVIEW_PATH_MARK in arg for arg in (record.args or ()))


class CameraSerialFilter(logging.Filter):
    """Gives a camera-layer record about one camera ("camera %s: ...") that camera as ``serial``."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "serial", None) is None and (serial := record_serial(record)) is not None:
            record.serial = serial
        return True


class JobContextFilter(logging.Filter):
    """Gives a record the ``job_id`` of the job the code runs for, unless it names one itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        job_id = JOB_ID.get()
        if job_id is not None and getattr(record, "job_id", None) is None:
            record.job_id = job_id
        return True


@contextlib.contextmanager
def job_context(job_id: int) -> Iterator[None]:
    """Everything logged inside (in this thread or task) carries ``job_id``."""
    token = JOB_ID.set(job_id)
    try:
        yield
    finally:
        JOB_ID.reset(token)


def log_config(log_format: LogFormat | str = LogFormat.JSON, level: str = "INFO") -> dict[str, Any]:
    """A ``logging.config.dictConfig`` for the service and uvicorn (its ``log_config``): one stream
    handler on standard error, the access log without previews."""
    if LogFormat(log_format) is LogFormat.JSON:
        formatter: dict[str, Any] = {
            "()": "pythonjsonlogger.json.JsonFormatter",
            "fmt": "{levelname}{name}{message}",
            "style": "{",
            "timestamp": True,
            "rename_fields": {"levelname": "level", "name": "logger"},
            "reserved_attrs": [*RESERVED_ATTRS, *UVICORN_EXTRAS],
        }
    else:
        formatter = {"format": "%(asctime)s %(levelname)s %(name)s: %(message)s"}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"service": formatter},
        "filters": {"job": {"()": JobContextFilter}, "camera": {"()": CameraSerialFilter},
                    "no_previews": {"()": PreviewAccessFilter}},
        "handlers": {
            "default": {"class": "logging.StreamHandler", "formatter": "service", "filters": ["job", "camera"],
                        "stream": "ext://sys.stderr"},
            "access": {"class": "logging.StreamHandler", "formatter": "service", "filters": ["no_previews"],
                       "stream": "ext://sys.stderr"},
        },
        "root": {"handlers": ["default"], "level": level},
        "loggers": {
            "uvicorn": {"handlers": [], "level": level, "propagate": True},
            "uvicorn.error": {"handlers": [], "level": level, "propagate": True},
            "uvicorn.access": {"handlers": ["access"], "level": level, "propagate": False},
        },
    }


def configure_logging(log_format: LogFormat | str = LogFormat.JSON, level: str = "INFO") -> None:
    """Log as :func:`log_config` says (in the server, a job process, ``booth recalibrate``)."""
    logging.config.dictConfig(log_config(log_format, level))
