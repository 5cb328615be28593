"""What serving cameras over DDS costs a host (run: pytest bench/test_dds_publish.py -m bench -s).

Three figures, at 848x480 depth (z16) and colour (rgb8), the booth's capture resolution:

1. The publishing cost of one frameset in-process (``DdsCameraServer.publish``: the copy into the
   message and pyrealdds' publish of image and metadata), CPU time, for the copy into the message's own
   buffer and for pyrealdds' documented ``list[int]`` path (a bytearray), with no reader.
2. A ``booth camera-host --playback`` process serving CAMERAS cameras to a librealsense client that
   reads every stream, at 6, 15 and 30 fps: the host's CPU (user + system, from /proc) per camera, and
   the frames the client got against those the host sent.
3. The whole booth (12 cameras) from one playback host at 15 fps: all listed (12 broadcasts from one
   process were once seen as 11), every frame delivered, and the CPU per camera against figure 2's.
4. A ``booth camera-host --devices --source-dds-domain`` relay between such a host and the client:
   the same path as USB cameras through pyrealsense2 (frame callbacks, metadata, publish), so its CPU
   per camera is a host's cost of serving a camera it reads with the SDK (a USB camera adds the SDK's
   USB transfer and, for colour, the YUYV to RGB conversion).

From these, ``cameras_per_2_core_host`` = how many cameras fit in 80 % of two cores. CPU time is used,
not wall time (the machine is shared); the load average is recorded with every figure.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.conftest import record
from cameras.camera_host_server import DdsCameraServer, ServedCamera, ServedFrame, pyrealdds
from cameras.dds import open_dds_context, wait_for_devices
from cameras.playback import read_recording
from cameras.recording_set import open_recording_set
from cameras.synth import synthesize
from tests.dds_booth import HostProcess, camera_hosts, free_domain

pytestmark = pytest.mark.bench

CAMERAS = 3  # per host, as in a booth of four PCs
RATES = (6, 15, 30)
WINDOW_S = 10.0  # CPU and frames are counted over this long, after SETTLE_S of streaming
SETTLE_S = 3.0
PUBLISHES = 200
HOST_BUDGET = 0.8  # of two cores: the rest for the OS, chrony and bursts
CORES = 2
TICKS_PER_S = os.sysconf("SC_CLK_TCK")
BOOTH_RATE = 15  # the whole booth (12 cameras) from one host, at the rate a 2-core booth PC runs
BENCH_SET = """\
base = "standard"
name = "dds-publish"
frames_per_position = 2
[cube]
heights_m = [1.15]
captures_per_height = 1
"""


@pytest.fixture(scope="module")
def full_size_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The standard booth's 12 cameras at 848x480, one position of two frames."""
    folder = tmp_path_factory.mktemp("dds-publish")
    scenario = folder / "scenario.toml"
    scenario.write_text(BENCH_SET, encoding="utf-8")
    synthesize(folder / "set", scenario=str(scenario), seed=3)
    return folder / "set"


def _load() -> float:
    return round(os.getloadavg()[0], 1)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def _publish_cost(recording: Any, fast: bool) -> float:
    """CPU ms per published frameset (depth + colour) of one in-process server without readers."""
    dds = pyrealdds()
    participant = dds.participant()
    participant.init(free_domain(), "dds-publish-bench")
    server = DdsCameraServer(participant, ServedCamera.of_recording(recording, 30))
    if not fast:
        for stream in server._streams.values():
            stream.image._address = None  # pyrealdds' own list[int] conversion (from a bytearray)
    depth, color = recording.depth.images[0], recording.color.images[0]
    started = time.process_time()
    for number in range(1, PUBLISHES + 1):
        now = time.time_ns()
        server.publish(ServedFrame(depth, now, number, color, now, number))
    cost = (time.process_time() - started) / PUBLISHES * 1000
    server.disconnect()
    return cost


class Reader:
    """Sensor-level streaming of every served camera into frame counters (no Python work per frame
    beyond a count)."""

    def __init__(self, context: Any, devices: dict[str, Any]) -> None:
        self.counts: dict[str, int] = dict.fromkeys(devices, 0)
        self.sensors: list[Any] = []
        for serial, device in devices.items():
            for sensor in device.query_sensors():
                profile = sensor.get_stream_profiles()[0]
                sensor.open(profile)
                sensor.start(self._counter(serial))
                self.sensors.append(sensor)

    def _counter(self, serial: str) -> Any:
        def count(_frame: Any) -> None:
            self.counts[serial] += 1

        return count

    def total(self) -> int:
        return sum(self.counts.values())

    def close(self) -> None:
        for sensor in self.sensors:
            sensor.stop()
            sensor.close()


def _measure(pid: int, context: Any, serials: list[str], fps: int) -> dict[str, float]:
    """The host ``pid``'s CPU per camera and the share of frames that reached the client, at ``fps``."""
    reader = Reader(context, wait_for_devices(context, serials))
    try:
        time.sleep(SETTLE_S)
        cpu, frames, started = _cpu_s(pid), reader.total(), time.monotonic()
        time.sleep(WINDOW_S)
        elapsed = time.monotonic() - started
        cpu_per_camera = (_cpu_s(pid) - cpu) / elapsed / len(serials)
        received = (reader.total() - frames) / (elapsed * fps * 2 * len(serials))
    finally:
        reader.close()
    return {"cpu_per_camera": round(cpu_per_camera, 4), "frames_received": round(received, 3),
            "cameras_per_2_core_host": int(CORES * HOST_BUDGET / cpu_per_camera), "load": _load()}


@pytest.fixture(scope="module")
def serials(full_size_set: Path) -> list[str]:
    return list(open_recording_set(full_size_set).booth.serials[:CAMERAS])


def test_publishing_cost_per_frame(full_size_set: Path, serials: list[str]) -> None:
    first = sorted(open_recording_set(full_size_set).positions)[0]
    recording = read_recording(full_size_set / first / f"{serials[0]}.bag")
    assert recording.depth_intrinsics.width == 848
    figures: dict[str, Any] = {
        "resolution": "848x480 z16 + rgb8",
        "publish_ms_per_frameset": {
            "own_buffer": round(float(np.median([_publish_cost(recording, True) for _ in range(3)])), 2),
            "list_int_from_bytearray": round(_publish_cost(recording, False), 2),
            "load": _load(),
        },
        "playback_host": {},
        "booth_from_one_host": {},
        "relay_host": {},
    }
    for fps in RATES:
        domain = free_domain()
        context = open_dds_context(domain)
        with camera_hosts(full_size_set, [serials], domain, fps=fps) as hosts:
            process = hosts.hosts[0].process
            assert process is not None
            figures["playback_host"][f"{fps}_fps"] = _measure(process.pid, context, serials, fps)
        del context
    booth = list(open_recording_set(full_size_set).booth.serials)
    domain = free_domain()
    context = open_dds_context(domain)
    with camera_hosts(full_size_set, [booth], domain, fps=BOOTH_RATE) as hosts:
        process = hosts.hosts[0].process
        assert process is not None
        figures["booth_from_one_host"] = {"cameras": len(booth), "fps": BOOTH_RATE,
                                          **_measure(process.pid, context, booth, BOOTH_RATE)}
    del context
    for fps in RATES:
        source, served = free_domain(), free_domain()
        context = open_dds_context(served)
        relay = HostProcess(["--devices", "--source-dds-domain", str(source), "--domain", str(served),
                             "--booth", str(full_size_set / "booth.toml"), "--fps", str(fps),
                             "--serials", ",".join(serials)], "relay")
        with camera_hosts(full_size_set, [serials], source, fps=fps):
            try:
                relay.start()
                assert relay.process is not None
                figures["relay_host"][f"{fps}_fps"] = _measure(relay.process.pid, context, serials, fps)
            finally:
                relay.end()
        del context
    record("dds_publish", figures)
    assert figures["publish_ms_per_frameset"]["own_buffer"] < figures["publish_ms_per_frameset"][
        "list_int_from_bytearray"]
    for host in ("playback_host", "relay_host"):
        for fps in RATES:
            assert figures[host][f"{fps}_fps"]["frames_received"] > 0.9, (host, fps)
    assert figures["booth_from_one_host"]["frames_received"] > 0.9
