"""Issue 16's targets, measured on a booth across four PCs (run: pytest bench/test_multihost.py -m bench -s).

The booth is ``tests/cameras/test_multihost.py``'s: four ``booth camera-host`` processes on loopback, one per
pillar (three cameras each), serve the quick virtual booth (12 cameras, 424 x 240 at 10 fps, 4 frames per
capture) over DDS to the service on a real HTTP port. Figures:

- request to answer of each capture of a whole session (8 positions; before each the hosts switch to it and
  the capture is posted CUBE_PLACED_S later; the burst, the stillness check and the durable writes):
  target <= 3 s; and request to the end of its cube check (every camera's extraction, kept for the
  calibration, which the service runs after answering), from the second capture on (the first also
  starts the extraction workers); then the session is calibrated and published, so that "the extrinsics
  are served throughout" below means something;
- a host stopped (SIGSTOP: a hung PC) and one killed (SIGKILL) 0.1 s into a capture: the capture's answer
  (503, the host and its cameras named, nothing kept) and the lost cameras shown not ready on
  ``GET /api/cameras``, both counted from the loss: target <= 10 s; the other hosts' cameras stay ready and
  are never restarted, the extrinsics are served throughout; the host's cameras ready again once it is back;
- ``booth doctor --json`` asking the running service (its default 5 s window over 12 cameras): target <= 15 s.

The machine is shared: the load (1-minute average, 2 cores) is recorded beside each figure.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from bench.conftest import record
from tests.cameras.test_live_dds import kill_hard
from tests.cameras.test_multihost import (
    CUBE_PLACED_S,
    DEADLINE_S,
    FPS,
    FRAMES,
    LOSS_AFTER_S,
    SESSION,
    Booth,
    _assert_failed_whole,
    _positions,
)
from tests.cameras.test_multihost import booth as four_pcs  # noqa: F401 - the fixture the bench runs on

pytestmark = [pytest.mark.bench, pytest.mark.timeout(3600)]

CAPTURE_BUDGET_S = 3.0
REPORTED_BUDGET_S = 10.0
DOCTOR_BUDGET_S = 15.0
DOCTOR_RUNS = 2
POLL_S = 0.1


def load() -> float:
    return round(os.getloadavg()[0], 2)


def seconds_until(condition: Any, what: str, since: float, deadline_s: float = DEADLINE_S) -> float:
    """Seconds from ``since`` (time.monotonic) until ``condition()`` held, polled every POLL_S."""
    while time.monotonic() - since < deadline_s:
        if condition():
            return round(time.monotonic() - since, 2)
        time.sleep(POLL_S)
    pytest.fail(f"not within {deadline_s:g} s: {what}")


UNDISTURBED = ("ready", "capturing")  # a camera's states while it streams (capturing: the capture's own burst)


class Watch:
    """Polls ``GET /api/cameras`` and ``GET /api/extrinsics`` in the background while a host is lost: when each
    lost camera was first shown neither ready nor capturing, whether any other camera was, and whether the
    extrinsics ever failed."""

    def __init__(self, booth: Booth, lost: list[str]) -> None:
        self.booth, self.lost = booth, lost
        self.since = time.monotonic()
        self.left_ready: dict[str, float] = {}
        self.others_not_ready: set[str] = set()
        self.extrinsics_failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="bench-watch")

    def __enter__(self) -> Watch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            for serial, camera in self.booth.cameras().items():
                if camera["state"] in UNDISTURBED:
                    continue
                if serial in self.lost:
                    self.left_ready.setdefault(serial, round(time.monotonic() - self.since, 2))
                else:
                    self.others_not_ready.add(serial)
            served = self.booth.api.get("/api/extrinsics", headers=self.booth.headers())
            self.extrinsics_failures += served.status_code != 200
            self._stop.wait(POLL_S)

    def reported_s(self) -> float | None:
        """Seconds from the loss until every lost camera was shown lost (None: some never were)."""
        return max(self.left_ready.values()) if len(self.left_ready) == len(self.lost) else None


def _restarts(booth: Booth, serials: list[str]) -> dict[str, tuple[int, int]]:
    streams = booth.app.state.context.backend.streams()
    return {serial: (streams[serial].starts, streams[serial].restarts) for serial in serials}


def _lose_a_host(booth: Booth, index: int, how: str) -> dict[str, Any]:
    """A capture during which host ``index`` is stopped (``how`` "stop") or killed ("kill"); its figures."""
    booth.wait_ready("all cameras streaming")
    lost = booth.hosts.groups[index]
    others = [serial for serial in booth.booth.serials if serial not in lost]
    session = booth.api.post("/api/sessions", json={}, headers=booth.headers()).json()["id"]
    before = _restarts(booth, others)
    figures: dict[str, Any] = {"host": f"pillar-{index + 1}", "cameras": lost, "load_before": load()}
    answers: list[Any] = []
    request = threading.Thread(target=lambda: answers.append(booth.api.post(
        f"/api/sessions/{session}/captures", json={"height": 1}, headers=booth.headers())))
    request.start()
    time.sleep(LOSS_AFTER_S)
    with Watch(booth, lost) as watch:
        lost_at = watch.since
        if how == "stop":
            booth.hosts.stop(index)
        else:
            kill_hard(booth.hosts, index)
        request.join(DEADLINE_S)
        assert answers, "the capture request did not return"
        figures["capture_failed_after_s"] = round(time.monotonic() - lost_at, 2)
        seconds_until(lambda: watch.reported_s() is not None, "the lost cameras shown not ready", lost_at)
        time.sleep(2.0)  # the others watched a little longer
    figures["cameras_not_ready_after_s"] = watch.reported_s()
    figures["others_left_ready"] = sorted(watch.others_not_ready)
    figures["extrinsics_failures"] = watch.extrinsics_failures
    _assert_failed_whole(booth, session, answers[0], f"pillar-{index + 1}", lost, before=[])
    figures["detail"] = answers[0].json()["detail"]
    figures["others_restarted"] = sorted(s for s, counts in _restarts(booth, others).items() if counts != before[s])

    back_at = time.monotonic()
    if how == "stop":
        booth.hosts.cont(index)
    else:
        booth.hosts.restart(index)
    figures["host_restart_s" if how == "kill" else "continued_s"] = round(time.monotonic() - back_at, 2)
    figures["ready_again_after_s"] = seconds_until(booth.all_ready, "the host's cameras ready again", back_at)
    again = booth.api.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=booth.headers())
    figures["captures_again"] = again.status_code == 201 and all(c["ok"] for c in again.json()["cameras"])
    assert _positions(booth, session) == ["h01-c1"]
    figures["load_after"] = load()
    return figures


def test_multihost_targets(four_pcs: Booth) -> None:  # noqa: F811 - the fixture imported above
    booth = four_pcs
    figures: dict[str, Any] = {"cameras": len(booth.booth.serials), "hosts": len(booth.hosts.groups),
                               "resolution": "424x240", "fps": FPS, "frames_per_capture": FRAMES,
                               "cpus": os.cpu_count(), "load_at_start": load()}
    started = time.monotonic()
    booth.wait_ready("all 12 cameras streaming from the four hosts")
    figures["all_ready_after_fixture_s"] = round(time.monotonic() - started, 2)

    session = booth.api.post("/api/sessions", json={"name": "bench"}, headers=booth.headers()).json()["id"]
    captures_s, checked_s, loads, frames_s, stillness_s = [], [], [], [], []
    backend = booth.app.state.context.backend
    for position in SESSION:
        booth.hosts.switch(position)
        time.sleep(CUBE_PLACED_S)
        asked = time.monotonic()
        response = booth.api.post(f"/api/sessions/{session}/captures", json={"height": int(position[1:3])},
                                  headers=booth.headers())
        captures_s.append(round(time.monotonic() - asked, 3))
        loads.append(load())
        frames_s.append(round(backend.last_capture_s["frames"], 3))
        stillness_s.append(round(backend.last_capture_s["stillness"], 3))
        assert response.status_code == 201, response.text
        assert all(camera["ok"] for camera in response.json()["cameras"]), response.text
        booth.app.state.context.desk.finish_check()
        checked_s.append(round(time.monotonic() - asked, 3))
        print(f"{position}: {captures_s[-1]:.2f} s, checked after {checked_s[-1]:.2f} s (frames {frames_s[-1]:.2f} s, "
              f"load {loads[-1]})", flush=True)
    warm = captures_s[1:]  # the first capture also starts the service's extraction workers
    figures["capture_s"] = {"each": captures_s, "first": captures_s[0], "median_after_first": statistics.median(warm),
                            "max_after_first": max(warm), "frames_each": frames_s, "stillness_each": stillness_s,
                            "checked_each": checked_s, "checked_median_after_first": statistics.median(checked_s[1:]),
                            "loads": loads, "target": CAPTURE_BUDGET_S}

    asked = time.monotonic()
    started_job = booth.api.post(f"/api/sessions/{session}/calibrate", headers=booth.headers())
    assert started_job.status_code == 202, started_job.text
    booth.app.state.context.worker.run_burst()
    job = booth.api.get(f"/api/jobs/{started_job.json()['job_id']}", headers=booth.headers()).json()
    assert job["status"] == "succeeded", job
    figures["calibrate_and_publish_s"] = round(time.monotonic() - asked, 2)

    doctor_s, doctor_loads = [], []
    for _ in range(DOCTOR_RUNS):
        asked = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "service.cli", "doctor", "--json", "--url", booth.url],
                              capture_output=True, text=True, timeout=DEADLINE_S,
                              env={**os.environ, "BOOTH_TOKEN": booth.operator})
        doctor_s.append(round(time.monotonic() - asked, 2))
        doctor_loads.append(load())
        assert done.returncode in (0, 1), done.stderr
    figures["doctor_s"] = {"each": doctor_s, "max": max(doctor_s), "loads": doctor_loads,
                           "window_s": "default (5)", "target": DOCTOR_BUDGET_S}

    figures["host_stopped"] = _lose_a_host(booth, 1, "stop")
    figures["host_killed"] = _lose_a_host(booth, 2, "kill")
    record("multihost", figures)

    assert max(warm) <= CAPTURE_BUDGET_S, figures["capture_s"]
    assert max(doctor_s) <= DOCTOR_BUDGET_S, figures["doctor_s"]
    for case in ("host_stopped", "host_killed"):
        lost = figures[case]
        assert lost["capture_failed_after_s"] <= REPORTED_BUDGET_S, lost
        assert lost["cameras_not_ready_after_s"] <= REPORTED_BUDGET_S, lost
        assert not lost["others_left_ready"] and not lost["others_restarted"], lost
        assert lost["extrinsics_failures"] == 0 and lost["captures_again"], lost
