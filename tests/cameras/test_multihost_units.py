"""The pure parts of a booth across PCs and of ``booth doctor``: booth.toml's ``[hosts]``, which host serves a
camera, when a lost host fails a capture whole, the host watcher's restarts, the depth-quality measures on
surfaces with known noise (and on a real D435's wall), and the doctor's checks and their thresholds."""

from __future__ import annotations

import dataclasses
import math
import time
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import pytest

from calibration.camera_model import Intrinsics
from calibration.depth_quality import fill_rate, flat_surface
from calibration.rgbd import RGBDFrame
from cameras.booth_config import BoothConfig, booth_config_to_toml, load_booth_config, parse_booth_config
from cameras.dds_hosts import HostWatcher, ServedBy
from cameras.doctor import (
    SUBPIXEL_WARN_PX,
    CameraCheck,
    DoctorReport,
    HostCheck,
    Severity,
    _Sample,
    _summarise,
    baseline_of,
    camera_findings,
    format_report,
    host_findings,
    version_tuple,
)
from cameras.errors import BoothConfigError, CameraDeviceError, CameraUnavailableError, FrameTimeoutError
from cameras.hosts import HostDirectory, host_losses, lost_hosts, quiet_after_s
from cameras.interface import CameraHealth, CameraState, StreamProfile
from cameras.live.streams import StreamState, StreamStatus
from cameras.playback import read_recording
from cameras.recording import Recording

ROWS = (("a1", "a2", "a3", "a4"), ("b1", "b2", "b3", "b4"))
PILLARS = {f"pillar-{col}": [row[col - 1] for row in ROWS] for col in (1, 2, 3, 4)}


def _booth(hosts: dict[str, list[str]] | None = None) -> BoothConfig:
    return parse_booth_config({"rows": [{"cameras": list(row)} for row in ROWS], "hosts": hosts or {}})


# -- booth.toml [hosts] --------------------------------------------------------------------------


def test_booth_toml_names_each_cameras_host_and_round_trips(tmp_path: Path) -> None:
    booth = _booth(PILLARS)
    path = tmp_path / "booth.toml"
    path.write_text(booth_config_to_toml(booth), encoding="utf-8")

    assert load_booth_config(path) == booth
    assert booth.host_of("b3") == "pillar-3" and booth.hosts["pillar-1"] == ("a1", "b1")
    assert _booth().host_of("a1") is None, "the table is optional: discovery needs no list"


@pytest.mark.parametrize(("hosts", "named"), [
    ({"pillar 1": ["a1"]}, "host name 'pillar 1' is not a host name"),
    ({"pillar-1": ["zz"]}, "hosts.pillar-1 names camera zz, which is not in any row"),
    ({"pillar-1": ["a1"], "pillar-2": ["a1"]}, "camera a1 is served by two hosts (pillar-1 and pillar-2)"),
    ({"pillar-1": []}, "host pillar-1 serves no camera"),
    ({"pillar-1": "a1"}, "hosts.pillar-1: Input should be a valid list"),
])
def test_a_bad_hosts_table_is_named(hosts: dict, named: str) -> None:
    with pytest.raises(BoothConfigError, match=r"booth\.toml") as error:
        _booth(hosts)
    assert named in str(error.value)


def test_an_unknown_key_is_still_an_error() -> None:
    with pytest.raises(BoothConfigError, match="host: unknown key"):
        parse_booth_config({"rows": [{"cameras": ["a1"]}], "host": {"x": ["a1"]}})


# -- which host serves a camera ---------------------------------------------------------------------


class _Announced:
    """What a DDS host watcher saw (the directory's only input from the network)."""

    def __init__(self, served: dict[str, str]) -> None:
        self.view = {serial: ServedBy(serial, host, True, 0.0) for serial, host in served.items()}

    def start(self) -> None: ...

    def close(self) -> None: ...

    def snapshot(self) -> dict[str, ServedBy]:
        return dict(self.view)


def test_the_announced_host_wins_and_booth_toml_names_the_rest() -> None:
    directory = HostDirectory(_booth({"pillar-1": ["a1", "b1"], "pillar-2": ["a2"]}),
                              watcher=_Announced({"a1": "pc-7", "a2": "", "a3": "pc-3"}))  # type: ignore[arg-type]

    assert directory.host_of("a1") == "pc-7", "what the host says beats the file"
    assert directory.host_of("a2") == "pillar-2", "a host that announces no name (rs-dds-adapter)"
    assert directory.host_of("b1") == "pillar-1", "a host that is down announces nothing"
    assert directory.host_of("b4") is None
    assert directory.hosts(["a1", "a2", "a3", "b1", "b4"]) == {"pc-7": ("a1",), "pillar-2": ("a2",),
                                                               "pc-3": ("a3",), "pillar-1": ("b1",)}


# -- a host lost during a capture ---------------------------------------------------------------------


def _recording(serial: str) -> Recording:
    """A camera's delivered burst: the policy looks at whether a camera delivered, not at its frames."""
    return Recording.__new__(Recording)


def _outcomes(failed: dict[str, CameraDeviceError]) -> dict[str, Recording | CameraDeviceError]:
    return {serial: failed.get(serial, _recording(serial)) for row in ROWS for serial in row}


def test_a_host_lost_mid_capture_fails_it_whole_even_where_its_cameras_delivered() -> None:
    outcomes = _outcomes({"a2": FrameTimeoutError("a2", "no frame in time (0 of 4 frames)"),
                          "b2": FrameTimeoutError("b2", "no frame in time (1 of 4 frames)")})
    everyone = {serial for row in ROWS for serial in row}
    hosts = {host: tuple(cameras) for host, cameras in PILLARS.items()}

    errors = host_losses(outcomes, hosts, everyone, silent_after={"a2", "b2"})

    assert set(errors) == everyone, "nothing of the capture is kept"
    assert isinstance(errors["a2"], CameraUnavailableError) and "host pillar-2 was lost during the capture" in str(
        errors["a2"]) and "0 of 4 frames" in str(errors["a2"])
    assert "abandoned whole: host pillar-2 (cameras a2, b2) was lost" in str(errors["a1"])
    assert "capture again once it is back" in str(errors["b4"])


def test_one_camera_failing_on_a_host_that_streams_on_is_that_cameras_failure() -> None:
    outcomes = _outcomes({"a3": FrameTimeoutError("a3", "no frame in time")})
    hosts = {host: tuple(cameras) for host, cameras in PILLARS.items()}
    everyone = set(outcomes)

    assert host_losses(outcomes, hosts, everyone, silent_after={"a3"}) == {}, "b3 of pillar-3 still streams"
    assert lost_hosts(outcomes, hosts, everyone, silent_after={"a3", "b3"}) == {"pillar-3": ("a3", "b3")}


def test_a_host_already_down_when_the_capture_began_leaves_the_others_capturing() -> None:
    outcomes = _outcomes({"a4": CameraUnavailableError("a4", "not connected"),
                          "b4": CameraUnavailableError("b4", "not connected")})
    hosts = {host: tuple(cameras) for host, cameras in PILLARS.items()}
    streaming_before = set(outcomes) - {"a4", "b4"}

    assert host_losses(outcomes, hosts, streaming_before, silent_after={"a4", "b4"}) == {}
    assert host_losses(outcomes, {}, set(outcomes), silent_after={"a4", "b4"}) == {}, "no hosts: per camera"


def test_quiet_means_three_frame_periods_and_at_least_a_second() -> None:
    assert quiet_after_s(30) == 1.0 and quiet_after_s(15) == 1.0 and quiet_after_s(1) == 3.0


# -- the host watcher ----------------------------------------------------------------------------------


def announce_then_die(connection: Connection, domain: int) -> None:
    """A watcher process that sees one camera and dies (run in a spawned process)."""
    connection.send(("ready", {}))
    connection.send(("view", {"s1": ServedBy("s1", f"host-{domain}", True, time.time())}))
    time.sleep(0.2)


def test_the_watcher_keeps_a_dead_processs_hosts_offline_and_starts_it_again() -> None:
    watcher = HostWatcher(7, target=announce_then_die, restart_after_s=0.1)
    watcher.start()
    try:
        deadline = time.monotonic() + 60
        while watcher.starts < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        view = watcher.snapshot()
    finally:
        watcher.close()
    assert watcher.starts >= 2, "a watcher process that died is started again"
    assert view["s1"].host == "host-7"


# -- depth quality -----------------------------------------------------------------------------------

WIDTH, HEIGHT, FOCAL_PX, BASELINE_M = 424, 240, 305.0, 0.055
INTRINSICS = Intrinsics(WIDTH, HEIGHT, FOCAL_PX, FOCAL_PX, WIDTH / 2, HEIGHT / 2)


def _rays() -> np.ndarray:
    cols, rows = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    return np.stack([(cols - INTRINSICS.ppx) / FOCAL_PX, (rows - INTRINSICS.ppy) / FOCAL_PX, np.ones_like(cols,
                                                                                                         float)], -1)


def _frame(depth_m: np.ndarray, disparity_noise_px: float, rng: np.random.Generator) -> RGBDFrame:
    """Depth as a stereo camera measures it: disparity f B / z with Gaussian noise, in 1 mm units."""
    disparity = FOCAL_PX * BASELINE_M / np.where(depth_m > 0, depth_m, np.inf)
    noisy = disparity + rng.normal(0.0, disparity_noise_px, depth_m.shape)
    measured = np.where((depth_m > 0) & (noisy > 0), FOCAL_PX * BASELINE_M / np.maximum(noisy, 1e-9), 0.0)
    raw = np.clip(np.round(measured / 0.001), 0, 65534).astype(np.uint16)
    return RGBDFrame("s", raw, 0.001, INTRINSICS, None, None, np.eye(4))


def _plane_depth(distance_m: float, tilt_deg: float) -> np.ndarray:
    """Depth of a wall ``distance_m`` ahead, turned ``tilt_deg`` about the vertical axis."""
    normal = np.array([math.sin(math.radians(tilt_deg)), 0.0, -math.cos(math.radians(tilt_deg))])
    rays = _rays()
    t = -distance_m / (rays @ normal)
    return t * rays[..., 2]


@pytest.mark.parametrize(("noise_px", "tilt_deg"), [(0.08, 0.0), (0.2, 35.0), (0.12, 50.0)])
def test_a_walls_subpixel_rms_is_the_disparity_noise_it_was_made_with(noise_px: float, tilt_deg: float,
                                                                     rng: np.random.Generator) -> None:
    depth = _plane_depth(1.8, tilt_deg)
    depth[:, : WIDTH // 4] = 0.9  # a box in front: no part of the wall
    surface = flat_surface(_frame(depth, noise_px, rng), BASELINE_M, rng)

    assert surface is not None and surface.angle_deg == pytest.approx(tilt_deg, abs=2.0)
    assert surface.subpixel_rms_px == pytest.approx(noise_px, rel=0.2)
    assert surface.share > 0.5 and 1.5 < surface.depth_m < 3.5  # a tilted wall reaches farther


def test_a_camera_far_noisier_than_a_d4xx_reads_above_the_doctors_threshold(rng: np.random.Generator) -> None:
    surface = flat_surface(_frame(_plane_depth(1.8, 20.0), 0.6, rng), BASELINE_M, rng)
    assert surface is not None and surface.subpixel_rms_px > SUBPIXEL_WARN_PX


def test_a_folded_curtain_reads_below_the_doctors_threshold(rng: np.random.Generator) -> None:
    x = _rays()[..., 0] * 1.5
    depth = 1.5 + 0.06 * np.sin(2 * math.pi * x / 0.25)  # folds 25 cm wide, 6 cm deep, 1.5 m away
    surface = flat_surface(_frame(depth, 0.08, rng), BASELINE_M, rng)
    assert surface is None or surface.subpixel_rms_px < SUBPIXEL_WARN_PX, "one frame cannot tell folds from noise"


def test_fill_rate_counts_measured_pixels() -> None:
    depth = np.full((10, 10), 1500, np.uint16)
    depth[:2] = 0
    depth[2, :5] = 65535
    assert fill_rate(depth) == pytest.approx(0.75) and fill_rate(np.zeros((0, 0), np.uint16)) == 0.0


def test_a_real_d435s_wall_is_found_and_its_noise_is_a_d4xxs(real_d435_bag: Path) -> None:
    frame = read_recording(real_d435_bag).frames()[0]
    surface = flat_surface(frame, baseline_of("Intel RealSense D435"), np.random.default_rng(0))

    assert surface is not None and 1.6 < surface.depth_m < 1.9 and surface.angle_deg < 20
    assert 0.05 < surface.subpixel_rms_px < 0.25, "a working D435 on a wall: about 0.1-0.2 px"


# -- the doctor's checks ---------------------------------------------------------------------------------

PROFILE = StreamProfile(424, 240, 424, 240, fps=15)


def _camera(**changes: object) -> CameraCheck:
    base = {"serial": "a1", "row": 1, "col": 1, "host": "pillar-1", "link": "DDS", "name": "Intel RealSense D415",
            "firmware": "05.16.00.01", "recommended_firmware": "", "state": "ready", "requested": "",
            "depth_size": "424x240", "color_size": "424x240", "fps": 15.0, "fill_rate": 0.95}
    return CameraCheck(**{**base, **changes})  # type: ignore[arg-type]


READY = CameraHealth("a1", CameraState.READY, True)


def _checks(camera: CameraCheck, health: CameraHealth | None = READY, mode: str = "streaming") -> dict[str, Severity]:
    return {f.check: f.severity for f in camera_findings(camera, _booth(), PROFILE, health, mode, 5.0, True)}


def test_a_healthy_camera_has_no_findings() -> None:
    assert _checks(_camera()) == {}


@pytest.mark.parametrize(("changes", "check", "severity"), [
    ({"link": "USB 2.1"}, "link", Severity.FAIL),
    ({"fps": 12.0}, "frame rate", Severity.WARN),
    ({"fps": 6.0}, "frame rate", Severity.FAIL),
    ({"dropped_frames": 3}, "drops", Severity.WARN),
    ({"incomplete_framesets": 2}, "framesets", Severity.WARN),
    ({"temperature_c": 52.0}, "temperature", Severity.WARN),
    ({"temperature_c": 61.0}, "temperature", Severity.FAIL),
    ({"fill_rate": 0.7}, "fill rate", Severity.WARN),
    ({"fill_rate": 0.3}, "fill rate", Severity.FAIL),
    ({"depth_size": "848x480"}, "profile", Severity.FAIL),
    ({"firmware": "05.13.00.50", "recommended_firmware": "05.16.00.01"}, "firmware", Severity.WARN),
    ({"restarts": 1}, "restarts", Severity.WARN),
])
def test_each_check_has_its_threshold(changes: dict, check: str, severity: Severity) -> None:
    assert _checks(_camera(**changes)) == {check: severity}


def test_thresholds_are_not_crossed_by_ordinary_values() -> None:
    ordinary = _camera(fps=14.0, dropped_frames=0, temperature_c=44.0, fill_rate=0.85, firmware="05.16.00.01",
                       recommended_firmware="05.15.01.00")
    assert _checks(ordinary) == {}


def test_a_missing_camera_names_its_host_and_what_to_check() -> None:
    health = CameraHealth("a1", CameraState.DISCONNECTED, False, detail="not connected")
    findings = camera_findings(_camera(), _booth(), PROFILE, health, "streaming", 5.0, True)

    assert [(f.check, f.severity) for f in findings] == [("connection", Severity.FAIL)]
    assert "host pillar-1 is on" in findings[0].fix and "booth-camera-host" in findings[0].fix


def test_a_hosts_bandwidth_and_clock_are_checked() -> None:
    cameras = {"a1": _camera()}
    within = HostCheck("pillar-1", "network", ("a1",), 30.0, 29.0, 110.0, clock_offset_ms=3.0)
    over = HostCheck("pillar-1", "network", ("a1",), 183.0, 150.0, 110.0, clock_offset_ms=250.0)
    gone = HostCheck("pillar-1", "network", ("a1",), 30.0, 0.0, 110.0)

    assert host_findings(within, cameras, PROFILE) == ()
    assert {f.check: f.severity for f in host_findings(over, cameras, PROFILE)} == {"bandwidth": Severity.FAIL,
                                                                                    "clock": Severity.WARN}
    unreachable = host_findings(gone, {"a1": _camera(state="disconnected")}, PROFILE)
    assert [f.check for f in unreachable] == ["host"] and "not reachable" in unreachable[0].detail


def _status(framesets: int, dropped: int, stamp_ms: float, arrived_s: float) -> StreamStatus:
    return StreamStatus("a1", StreamState.STREAMING, None, 40, arrived_s, 0.0, 0.0, "", dropped, 0, 1, 0, 0, 0,
                        41.5, framesets, stamp_ms, "system_time")


def test_the_window_measures_rates_drops_and_the_clock_offset() -> None:
    # a camera at 15 fps whose host's clock runs 250 ms behind this PC's (the frames arrive 250 ms "late")
    samples = [_Sample(t, {"a1": _status(int(15 * t), 2 if t == 5.0 else 0, 1e6 + 1000 * t, 1e3 + t + 0.25)})
               for t in (0.0, 2.5, 5.0)]
    window = _summarise(samples)

    assert window.fps["a1"] == pytest.approx(15.0) and window.dropped["a1"] == 2
    assert window.offsets_ms["a1"] == pytest.approx(250.0)


def test_firmware_versions_compare_as_numbers_and_baselines_come_from_the_model() -> None:
    assert version_tuple("05.16.00.01") > version_tuple("05.9.14.0") and version_tuple("x") == ()
    assert baseline_of("Intel RealSense D415") == 0.055 and baseline_of("Intel RealSense D455") == 0.095
    assert baseline_of("Intel RealSense D435I") == 0.050 and baseline_of("something") == 0.050


def test_the_text_report_lists_every_camera_and_the_findings_worst_first() -> None:
    warm = _camera(serial="a2", col=2, temperature_c=52.0)
    hot = _camera(serial="a3", col=3, temperature_c=63.0)
    cameras = [dataclass_with_findings(c) for c in (_camera(), warm, hot)]
    report = DoctorReport("2026-12-12T10:00:00Z", 5.0, "live", "service", tuple(cameras), ())
    text = format_report(report.to_dict())

    assert text.startswith("booth doctor: FAIL (live booth") and all(s in text for s in ("a1", "a2", "a3"))
    assert text.index("FAIL camera a3") < text.index("WARN camera a2") and "fix: free its vents" in text


def dataclass_with_findings(camera: CameraCheck) -> CameraCheck:
    return dataclasses.replace(camera, findings=camera_findings(camera, _booth(), PROFILE, READY, "streaming", 5.0,
                                                                True))
