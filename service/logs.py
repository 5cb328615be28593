"""Logging: what the service's logs must never carry (camera previews show the inside of the booth)."""

from __future__ import annotations

import logging

PREVIEW_PATH_MARK = "/preview"  # the access-log path of GET /api/cameras/{serial}/preview


class PreviewAccessFilter(logging.Filter):
    """Keeps camera-preview requests out of the access log: previews show the inside of the booth."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(isinstance(arg, str) and PREVIEW_PATH_MARK in arg for arg in (record.args or ()))
