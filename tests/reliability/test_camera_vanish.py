"""A camera vanishing mid-capture and coming back (playback fault injection), through the API: that
capture records the other eleven and reports the vanished camera by serial, the camera list shows
it disconnected until it is back, the next capture has every camera again, and reads
(``GET /api/extrinsics``, ``GET /api/cameras``) keep answering from other threads throughout."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from cameras.interface import Fault, FaultKind
from cameras.isolation import IsolatedPool
from cameras.playback_backend import PlaybackBackend
from tests.reliability.test_disk_full import Service, running_service

VANISHING = "213622070203"  # row 2, column 3
VANISHES_IN_CAPTURE = 2  # the second burst loses it after one frame; it is back for the third
FRAMES_BEFORE_VANISHING = 1
READ_PATHS = ("/api/extrinsics", "/api/cameras")
JOIN_S = 60.0  # bounded wait for the reader threads to stop


@dataclass
class Reads:
    """Every read the background readers made: (path, status, started s, ended s) and any exception."""

    done: list[tuple[str, int, float, float]] = field(default_factory=list)
    errors: list[BaseException] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def during(self, start_s: float, end_s: float) -> list[tuple[str, int, float, float]]:
        with self.lock:
            return [read for read in self.done if read[2] < end_s and read[3] > start_s]


def read_until(service: Service, stop: threading.Event, reads: Reads, path: str) -> None:
    headers = service.reader if path == "/api/extrinsics" else service.operator
    while not stop.is_set():
        started = time.monotonic()
        try:
            status = service.client.get(path, headers=headers).status_code
        except BaseException as error:  # a read that does not answer is the failure this test looks for
            with reads.lock:
                reads.errors.append(error)
            return
        with reads.lock:
            reads.done.append((path, status, started, time.monotonic()))


def camera_states(service: Service) -> dict[str, str]:
    cameras = service.client.get("/api/cameras", headers=service.operator)
    assert cameras.status_code == 200
    return {camera["serial"]: camera["state"] for camera in cameras.json()["data"]}


def test_a_camera_vanishing_mid_capture_costs_that_capture_only_its_frames_and_reads_keep_answering(
    tmp_path: Path, recordings: Path, read_pool: IsolatedPool
) -> None:
    fault = Fault(VANISHING, FaultKind.VANISH, at_capture=VANISHES_IN_CAPTURE, until_capture=VANISHES_IN_CAPTURE + 1,
                  after_frames=FRAMES_BEFORE_VANISHING)
    backend = PlaybackBackend(recordings, faults=[fault], pool=read_pool)
    with running_service(tmp_path / "data", backend, recordings, min_free_bytes=0) as service:
        stop, reads = threading.Event(), Reads()
        readers = [threading.Thread(target=read_until, args=(service, stop, reads, path)) for path in READ_PATHS]
        for reader in readers:
            reader.start()
        windows, responses, states = [], [], []
        try:
            for height in (1, 2, 3):
                started = time.monotonic()
                responses.append(service.capture(height))
                windows.append((started, time.monotonic()))
                states.append(camera_states(service))
        finally:
            stop.set()
            for reader in readers:
                reader.join(JOIN_S)
        events = [e for e in service.capture_events() if e["status"] != "running"]
        folder = service.session_folder

    assert [r.status_code for r in responses] == [201, 201, 201], [r.text for r in responses]
    before, vanished, back = (r.json() for r in responses)
    assert all(c["ok"] for c in before["cameras"]) and all(c["ok"] for c in back["cameras"])
    lost = {c["serial"]: c for c in vanished["cameras"] if not c["ok"]}
    assert list(lost) == [VANISHING] and lost[VANISHING]["file"] is None
    assert lost[VANISHING]["error"] == (f"camera {VANISHING}: disconnected after {FRAMES_BEFORE_VANISHING} of 4 "
                                        "frames (simulated unplug)")
    assert sum(c["ok"] for c in vanished["cameras"]) == 11
    assert not (folder / vanished["position"] / f"{VANISHING}.bag").exists()
    assert len(list((folder / vanished["position"]).glob("*.bag"))) == 11
    assert [e["failed"] for e in events] == [[], [VANISHING], []] and [e["written"] for e in events] == [12, 11, 12]
    assert states[1][VANISHING] == "disconnected" and states[2][VANISHING] == "ready"
    assert {state for serial, state in states[1].items() if serial != VANISHING} == {"ready"}

    assert reads.errors == [] and all(reader.is_alive() is False for reader in readers)
    assert {status for _, status, _, _ in reads.done} == {200}
    for start_s, end_s in windows:  # the reads went on while each capture ran
        assert {path for path, _, _, _ in reads.during(start_s, end_s)} == set(READ_PATHS)
