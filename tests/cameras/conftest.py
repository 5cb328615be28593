"""Fixtures the camera-layer suites share: the contract booth's scenario and a pool of readers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from cameras.isolation import IsolatedPool
from tests.cameras.test_backend_contract import write_scenario


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("scenario"))


@pytest.fixture(scope="module")
def read_pool() -> Iterator[IsolatedPool]:
    """One pool of playback readers per module: spawning one per test would dominate its time."""
    pool = IsolatedPool(workers=1)
    yield pool
    pool.shutdown()
