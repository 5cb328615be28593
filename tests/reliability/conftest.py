"""Fixtures the fault tests share: the quick virtual booth's recordings and a crash-isolated reader pool."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from cameras.isolation import IsolatedPool
from tests.service.test_api import quick_recordings


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)


@pytest.fixture(scope="module")
def read_pool() -> Iterator[IsolatedPool]:
    pool = IsolatedPool(workers=2)
    yield pool
    pool.shutdown()
