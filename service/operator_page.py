"""The operator page (``web/``: static files, no build step, no CDN), served at ``/`` when present."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


def mount_operator_page(app: FastAPI) -> None:
    """Serve ``web/`` at ``/`` (mounted last: every route declared before it wins)."""
    if (WEB_DIR / "index.html").is_file():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
