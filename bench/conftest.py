"""Benchmarks share one rendered standard booth per session (rendering it is itself measured)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from cameras.synth import synthesize

RESULTS = Path(__file__).parent / "results"
STANDARD_SEED = 1


def record(name: str, values: dict) -> None:
    """Keep a benchmark's figures in bench/results/<name>.json and print them."""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(values, indent=2) + "\n", encoding="utf-8")
    print(f"\n{name}: {json.dumps(values, indent=2)}")


@pytest.fixture(scope="session")
def standard_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "standard"
    started = time.perf_counter()
    summary = synthesize(out, scenario="standard", seed=STANDARD_SEED)
    record("synth_standard", {"recordings": summary.recordings, "elapsed_s": round(time.perf_counter() - started, 1)})
    return out
