"""Benchmarks share one rendered booth per scenario per session (rendering the standard one is itself measured)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from cameras.synth import synthesize

RESULTS = Path(__file__).parent / "results"
# Optional: a folder with already rendered sets (<folder>/quick, standard, hard, rendered with the
# seeds below) to measure instead of rendering them again; the render time is then not recorded.
REUSE_SETS_ENV = "BENCH_SETS_DIR"
STANDARD_SEED = 1
QUICK_SEED = 11  # the quick set the tests use
HARD_SEED = 1


def _reused(name: str) -> Path | None:
    folder = os.environ.get(REUSE_SETS_ENV)
    candidate = Path(folder) / name if folder else None
    return candidate if candidate is not None and (candidate / "booth.toml").is_file() else None


def record(name: str, values: dict) -> None:
    """Keep a benchmark's figures in bench/results/<name>.json and print them."""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(values, indent=2) + "\n", encoding="utf-8")
    print(f"\n{name}: {json.dumps(values, indent=2)}")


@pytest.fixture(scope="session")
def quick_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if (reused := _reused("quick")) is not None:
        return reused
    out = tmp_path_factory.mktemp("bench") / "quick"
    synthesize(out, scenario="quick", seed=QUICK_SEED)
    return out


@pytest.fixture(scope="session")
def hard_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if (reused := _reused("hard")) is not None:
        return reused
    out = tmp_path_factory.mktemp("bench") / "hard"
    synthesize(out, scenario="hard", seed=HARD_SEED)
    return out


@pytest.fixture(scope="session")
def standard_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if (reused := _reused("standard")) is not None:
        return reused
    out = tmp_path_factory.mktemp("bench") / "standard"
    started = time.perf_counter()
    summary = synthesize(out, scenario="standard", seed=STANDARD_SEED)
    record("synth_standard", {"recordings": summary.recordings, "elapsed_s": round(time.perf_counter() - started, 1)})
    return out
