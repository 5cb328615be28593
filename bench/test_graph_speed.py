"""The paper's graph calibration on the seeded synthetic 3 x 4 booth (12 cameras x 24 positions,
perfect correspondences): its runtime, which the default suite no longer asserts (a loaded CI
machine made the old 2 s bound fail). Run: pytest bench/test_graph_speed.py -m bench -s."""

from __future__ import annotations

import os
import time

import pytest

from bench.conftest import record
from calibration.graph_calibration import calibrate_paper
from tests.calibration.synthetic import make_booth

pytestmark = pytest.mark.bench

SEEDS = (0, 1, 2)
REPEATS = 3  # per seed; the best of them is the figure (the others are the machine's load)
RUNTIME_BUDGET_S = 2.0  # about 0.25 s measured; the bound only catches blow-ups


def test_graph_calibration_speed() -> None:
    best_s = {}
    for seed in SEEDS:
        booth = make_booth(seed)
        times = []
        for _ in range(REPEATS):
            started = time.perf_counter()
            result = calibrate_paper(booth.observations, booth.rows)
            times.append(time.perf_counter() - started)
        assert not result.uncalibrated
        best_s[seed] = min(times)
    record("graph_speed", {"cameras": 12, "positions": 24, "best_s_per_seed": {str(k): round(v, 3)
                                                                                for k, v in best_s.items()},
                           "load_average_1min": round(os.getloadavg()[0], 2)})
    assert max(best_s.values()) < RUNTIME_BUDGET_S
