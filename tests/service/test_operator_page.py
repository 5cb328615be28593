"""The operator page is found as package data, and a service without it refuses to start, naming what is missing."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from service import operator_page
from service.app import create_app
from service.operator_page import OperatorPageError, operator_page_directory
from service.settings import load_settings


def fake_page(root: Path, package: str, index: str | None) -> None:
    (root / package).mkdir()
    (root / package / "__init__.py").write_text("")
    if index is not None:
        (root / package / "index.html").write_text(index)
        (root / package / "app.js").write_text("")


@pytest.fixture
def page_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    name = f"fake_page_{tmp_path.name}"
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(operator_page, "PAGE_PACKAGE", name)
    yield name
    sys.modules.pop(name, None)


def test_the_page_of_this_installation_is_complete() -> None:
    folder = operator_page_directory()
    assert (folder / "index.html").is_file() and (folder / "app.js").is_file()


def test_a_missing_page_package_is_an_error_naming_it(page_package: str) -> None:
    with pytest.raises(OperatorPageError, match=f"no package '{page_package}'"):
        operator_page_directory()


def test_a_page_without_its_index_is_an_error_naming_the_file(tmp_path: Path, page_package: str) -> None:
    fake_page(tmp_path, page_package, index=None)
    with pytest.raises(OperatorPageError, match=r"index\.html is missing"):
        operator_page_directory()


def test_a_file_the_index_links_to_that_is_missing_is_named(tmp_path: Path, page_package: str) -> None:
    fake_page(tmp_path, page_package, '<script src="app.js"></script><link href="styles.css"><a href="#x"></a>'
                                      '<a href="https://example.org/">x</a><link href="/api/x">')
    with pytest.raises(OperatorPageError, match=r"styles\.css missing"):
        operator_page_directory()


def test_the_service_refuses_to_start_without_its_page(tmp_path: Path, page_package: str) -> None:
    with pytest.raises(OperatorPageError, match="operator page is not installed"):
        create_app(load_settings(data_dir=tmp_path / "data", nightly_cron=""))
