"""Where the operator page's files are: the ``web`` package's data, found with ``importlib.resources``,
so a checkout, an editable install and an installed wheel serve the same page.

A service without its page is broken, not headless: a missing package, ``index.html`` or any file
``index.html`` links to is an error at start-up that names it (the page used to vanish silently
when the wheel held no file of ``web/``).
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from service.store import ServiceError

PAGE_PACKAGE = "web"
INDEX = "index.html"
# the page's own files that index.html names: href= and src= values that are neither absolute,
# nor another scheme, nor an anchor
_LOCAL_LINK = re.compile(r"""(?:href|src)="(?![a-z][a-z0-9+.-]*:|/|#)([^"?#]+)""", re.IGNORECASE)


class OperatorPageError(ServiceError):
    """Raised at start-up when the operator page's files are not installed; names what is missing."""


def operator_page_directory() -> Path:
    """The folder of the operator page's files (the ``web`` package), checked: ``index.html`` and
    every file it links to exist. ``OperatorPageError`` otherwise."""
    try:
        root = resources.files(PAGE_PACKAGE)
    except ModuleNotFoundError as error:
        raise OperatorPageError(f"the operator page is not installed: no package {PAGE_PACKAGE!r} "
                                "(reinstall the booth-calibration wheel)") from error
    folder = Path(str(root))
    if not folder.is_dir():  # a zipped install: StaticFiles serves folders only
        raise OperatorPageError(f"the operator page's package {PAGE_PACKAGE!r} is not a folder on disk: {root}")
    index = folder / INDEX
    if not index.is_file():
        raise OperatorPageError(f"the operator page is incomplete: {index} is missing (reinstall the wheel)")
    missing = [name for name in _LOCAL_LINK.findall(index.read_text(encoding="utf-8")) if not (folder / name).is_file()]
    if missing:
        raise OperatorPageError(f"the operator page is incomplete: {', '.join(sorted(set(missing)))} missing "
                                f"from {folder} (reinstall the wheel)")
    return folder


def mount_operator_page(app: FastAPI) -> None:
    """Serve the operator page at ``/`` (mounted last: every route declared before it wins);
    ``OperatorPageError`` when its files are missing (``operator_page_directory``)."""
    app.mount("/", StaticFiles(directory=operator_page_directory(), html=True), name="web")
