"""Exports that reconstruction software reads (issue 17, item 2): the document's intrinsics, the
Open3D export read back by Open3D, the depth-correction maps, and ``booth fuse`` against the virtual
booth's known scene, using the extrinsics and depth corrections the default calibration produced
on the quick booth (not the true ones)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from calibration.camera_model import Distortion, Intrinsics, deproject
from calibration.depth_model import DepthCorrection, field_terms
from calibration.transforms import invert_transform
from cameras.playback import read_recording
from cameras.virtual_booth.layout import Material, VirtualBooth, build_booth
from cameras.virtual_booth.render import render_recording, render_surfaces
from cameras.virtual_booth.scenario import load_scenario
from service.cli import main
from service.exports import DEPTH_TRAJECTORY, OPEN3D_MANIFEST, depth_correction_map
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument, load_extrinsics
from service.fusion import FusionError, capture_files, fuse_recordings, merged_depth_raw
from tests.service.scene_truth import SceneTruth, landing_error_m, signed_distances
from tests.service.test_api import QUICK_SEED, quick_recordings

POSITION = "h01-c1"
LANDING_BOUND_M = 0.002  # issue 17: every camera's points on the known scene within 2 mm RMS
PATCH_M, PATCH_MIN_POINTS = 0.05, 50  # noise averaged over 5 cm patches of at least 50 points
MIN_FLOOR_POINTS = 500
MESH_VOXEL_MM = 16  # coarse: the test checks the mesh, not its detail
UNCORRECTED_WORSE = 1.5  # without its depth correction the same capture lands clearly worse


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)


@pytest.fixture(scope="module")
def calibrated(recordings: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default method's calibration of the quick booth (poses, depth scales and fields)."""
    out = tmp_path_factory.mktemp("exports") / "extrinsics.json"
    assert main(["calibrate", str(recordings), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def document(calibrated: Path) -> ExtrinsicsDocument:
    return load_extrinsics(calibrated)


@pytest.fixture(scope="module")
def booth() -> VirtualBooth:
    return build_booth(load_scenario("quick"), QUICK_SEED)


def test_the_document_carries_what_each_recording_says_about_its_sensors(
    recordings: Path, calibrated: Path, document: ExtrinsicsDocument
) -> None:
    stored = json.loads(calibrated.read_text())["cameras"]
    keys = {"depth_intrinsics", "color_intrinsics", "T_color_from_depth", "depth_units_m"}
    assert all(keys <= set(camera) for camera in stored)
    for camera in document.cameras:
        recording = read_recording(recordings / POSITION / f"{camera.serial}.bag")
        sensors = camera.sensors()
        assert sensors is not None
        assert sensors.depth_intrinsics == recording.depth_intrinsics
        assert sensors.color_intrinsics == recording.color_intrinsics
        assert sensors.color_intrinsics.model is Distortion.BROWN_CONRADY
        np.testing.assert_allclose(sensors.color_from_depth, recording.color_from_depth, atol=1e-12)
        assert sensors.depth_units_m == recording.depth_scale


def test_a_document_without_the_new_keys_still_loads_and_keeps_its_keys(document: ExtrinsicsDocument) -> None:
    old = document.model_dump(mode="json")
    for camera in old["cameras"]:
        for key in ("depth_intrinsics", "color_intrinsics", "T_color_from_depth", "depth_units_m"):
            camera.pop(key)
    loaded = ExtrinsicsDocument.model_validate(old)
    assert loaded.sensors() == {}
    assert loaded.model_dump(mode="json") == old


def test_open3d_reads_the_export_back_with_the_document_s_poses_and_intrinsics(
    calibrated: Path, document: ExtrinsicsDocument, tmp_path: Path
) -> None:
    out = tmp_path / "open3d"
    assert main(["export", str(calibrated), "--format", "open3d", "--out", str(out)]) == 0

    manifest = json.loads((out / OPEN3D_MANIFEST).read_text())
    trajectory = o3d.io.read_pinhole_camera_trajectory(str(out / DEPTH_TRAJECTORY))
    assert [entry["serial"] for entry in manifest["cameras"]] == [c.serial for c in document.cameras]
    assert len(trajectory.parameters) == len(document.cameras)
    for camera, entry, in_trajectory in zip(document.cameras, manifest["cameras"], trajectory.parameters, strict=True):
        sensors = camera.sensors()
        depth = o3d.io.read_pinhole_camera_parameters(str(out / entry["depth"]))
        color = o3d.io.read_pinhole_camera_parameters(str(out / entry["color"]))
        # Open3D's extrinsic is camera-from-world: the inverse of the document's T_reference_from_camera
        np.testing.assert_allclose(np.linalg.inv(depth.extrinsic), camera.matrix, atol=1e-9)
        np.testing.assert_allclose(in_trajectory.extrinsic, depth.extrinsic, atol=1e-12)
        np.testing.assert_allclose(color.extrinsic, sensors.color_from_depth @ invert_transform(camera.matrix),
                                   atol=1e-9)
        np.testing.assert_allclose(depth.intrinsic.intrinsic_matrix, sensors.depth_intrinsics.K, atol=1e-9)
        np.testing.assert_allclose(color.intrinsic.intrinsic_matrix, sensors.color_intrinsics.K, atol=1e-9)
        assert (color.intrinsic.width, color.intrinsic.height) == (sensors.color_intrinsics.width,
                                                                    sensors.color_intrinsics.height)
        assert entry["color_distortion"] == {"model": "brown_conrady", "coeffs": list(sensors.color_intrinsics.coeffs)}
        depth_map = np.load(out / entry["depth_correction"])
        assert depth_map.dtype == np.float32 and depth_map.shape == (sensors.depth_intrinsics.height,
                                                                     sensors.depth_intrinsics.width)


def test_an_existing_open3d_folder_is_kept_without_force(calibrated: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "open3d"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert main(["export", str(calibrated), "--format", "open3d", "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and (out / "mine.txt").read_text() == "keep"
    assert main(["export", str(calibrated), "--format", "open3d", "--out", str(out), "--force"]) == 0
    assert not (out / "mine.txt").exists() and (out / OPEN3D_MANIFEST).is_file()


def test_the_map_times_raw_depth_is_the_calibrations_own_corrected_depth(rng: np.random.Generator) -> None:
    """At random pixels and depths, on a camera with lens distortion, a booth.toml factor and a field."""
    intrinsics = Intrinsics(424, 240, 305.0, 306.0, 211.2, 118.7, Distortion.BROWN_CONRADY,
                            (0.02, -0.01, 0.001, -0.0005, 0.002))
    correction = DepthCorrection(1.004, tuple(rng.normal(0, 0.002, len(field_terms()))), width=424, height=240)
    booth_factor, units_m = 0.995, 0.001
    camera = CameraExtrinsics(serial="1", row=1, col=1, T_reference_from_camera=np.eye(4).tolist(),
                              depth_scale=booth_factor * correction.scale, depth_correction=correction.to_dict())
    depth_map = depth_correction_map(camera, intrinsics)

    pixels = np.column_stack([rng.integers(0, 424, 500), rng.integers(0, 240, 500)])
    raw = rng.integers(300, 6000, 500)
    # what feature extraction measures (recorded depth x booth.toml's factor), then what the calibration applies
    measured = deproject(intrinsics, pixels.astype(np.float64), raw * units_m * booth_factor)
    corrected = correction.apply(measured, intrinsics)
    np.testing.assert_allclose(depth_map[pixels[:, 1], pixels[:, 0]] * raw * units_m, corrected[:, 2], rtol=1e-6)


def test_a_map_for_another_image_size_is_refused_naming_the_camera() -> None:
    correction = DepthCorrection(1.0, (0.001,) * len(field_terms()), width=848, height=480)
    camera = CameraExtrinsics(serial="213622070102", row=1, col=2, T_reference_from_camera=np.eye(4).tolist(),
                              depth_correction=correction.to_dict())
    with pytest.raises(Exception, match=r"213622070102.*848x480"):
        depth_correction_map(camera, Intrinsics(424, 240, 300.0, 300.0, 212.0, 120.0))


@pytest.fixture(scope="module")
def clean_capture(booth: VirtualBooth) -> dict[str, object]:
    """Every camera's recording of POSITION without random noise, holes or flying pixels: what is left
    is what a calibration must correct (depth scale bias, smooth depth error) and 1 mm quantisation."""
    noise = dataclasses.replace(booth.scenario.noise, depth_sigma_at_1m_m=0.0, hole_fraction=0.0,
                                flying_pixel_fraction=0.0)
    clean = dataclasses.replace(booth, scenario=dataclasses.replace(booth.scenario, noise=noise))
    rng = np.random.default_rng(5)
    return {camera.serial: render_recording(clean, camera.serial, POSITION, rng) for camera in clean.cameras}


def test_fused_points_land_on_the_known_scene_within_2_mm(booth: VirtualBooth, document: ExtrinsicsDocument,
                                                          clean_capture: dict[str, object]) -> None:
    recordings = clean_capture
    truth = SceneTruth(booth, POSITION)
    fused = fuse_recordings(recordings, document, document.transforms())
    assert [scan.serial for scan in fused.scans] == [camera.serial for camera in booth.cameras]
    rms_m = {scan.serial: float(np.sqrt(np.mean(truth.distances(scan.points) ** 2))) for scan in fused.scans}
    assert max(rms_m.values()) < LANDING_BOUND_M, rms_m

    # the depth scale and field are part of it: without them the same capture lands clearly worse
    rigid = document.model_copy(update={"cameras": [c.model_copy(update={"depth_scale": 1.0, "depth_correction": None})
                                                    for c in document.cameras]})
    uncorrected = fuse_recordings(recordings, rigid, rigid.transforms())
    worse = [float(np.sqrt(np.mean(truth.distances(scan.points) ** 2))) for scan in uncorrected.scans]
    assert np.mean(worse) > UNCORRECTED_WORSE * np.mean(list(rms_m.values())), (worse, rms_m)


def test_cube_points_are_coloured_green_from_the_colour_stream(booth: VirtualBooth, document: ExtrinsicsDocument,
                                                              clean_capture: dict[str, object]) -> None:
    fused = fuse_recordings(clean_capture, document, document.transforms())
    grey_floors = 0
    for scan in fused.scans:
        labels = render_surfaces(booth, scan.serial, POSITION)
        rows, cols = scan.pixels[:, 1].astype(int), scan.pixels[:, 0].astype(int)
        cube = labels[rows, cols] == Material.CUBE
        red, green, blue = np.median(scan.colors[cube], axis=0)
        assert green > 1.3 * max(red, blue), (scan.serial, red, green, blue)
        floor = labels[rows, cols] == Material.FLOOR
        if floor.sum() > MIN_FLOOR_POINTS:
            red, green, blue = np.median(scan.colors[floor], axis=0)
            assert green < 1.3 * max(red, blue), (scan.serial, red, green, blue)
            grey_floors += 1
    assert grey_floors


def test_booth_fuse_of_a_recorded_capture_lands_within_2_mm_and_writes_a_coloured_ply(
    recordings: Path, calibrated: Path, document: ExtrinsicsDocument, booth: VirtualBooth, tmp_path: Path
) -> None:
    """The recorded (noisy, single-frame) capture: stereo noise of 4-6 mm per point at 1.5-2.5 m is
    averaged over patches; where the surfaces land is what the calibration decides."""
    out = tmp_path / "scan.ply"
    assert main(["fuse", str(recordings), "--position", POSITION, "--extrinsics", str(calibrated),
                 "--out", str(out)]) == 0
    cloud = o3d.io.read_point_cloud(str(out))
    assert cloud.has_colors() and len(cloud.points) > 500_000

    truth = SceneTruth(booth, POSITION)
    points = np.asarray(cloud.points)
    from service.fusion import fuse_capture  # noqa: PLC0415 - the same fusion, per camera

    fused = fuse_capture(capture_files(recordings / POSITION), document, document.transforms())
    assert sum(len(scan.points) for scan in fused.scans) == len(points)
    for scan in fused.scans:
        signed = signed_distances(truth, scan.points, scan.frame_from_camera[:3, 3])
        assert landing_error_m(scan.points, signed, PATCH_M, PATCH_MIN_POINTS) < LANDING_BOUND_M, scan.serial
        assert np.percentile(np.abs(signed), 99.5) < 0.03, f"{scan.serial}: flying pixels left in"


def test_booth_fuse_mesh_is_a_coloured_tsdf_mesh_on_the_scene(
    recordings: Path, calibrated: Path, booth: VirtualBooth, tmp_path: Path
) -> None:
    out = tmp_path / "mesh.ply"
    assert main(["fuse", str(recordings / POSITION), "--extrinsics", str(calibrated), "--out", str(out),
                 "--mesh", "--voxel-mm", str(MESH_VOXEL_MM)]) == 0
    mesh = o3d.io.read_triangle_mesh(str(out))
    assert len(mesh.triangles) > 10_000 and mesh.has_vertex_colors()
    # marching cubes places vertices within a voxel of the averaged surface, from single noisy frames
    distances = SceneTruth(booth, POSITION).distances(np.asarray(mesh.vertices))
    assert np.median(distances) < MESH_VOXEL_MM / 2 / 1000


def test_fuse_names_what_is_wrong_with_its_input(recordings: Path, calibrated: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "scan.ply"
    assert main(["fuse", str(recordings), "--extrinsics", str(calibrated), "--out", str(out)]) == 1
    assert "name one with --position" in capsys.readouterr().err
    assert main(["fuse", str(tmp_path), "--extrinsics", str(calibrated), "--out", str(out)]) == 1
    assert "no .bag or .db3 recordings" in capsys.readouterr().err
    out.write_text("kept")
    assert main(["fuse", str(recordings / POSITION), "--extrinsics", str(calibrated), "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_text() == "kept"
    with pytest.raises(FusionError, match="no position 'h09-c9'"):
        capture_files(recordings, "h09-c9")


def test_a_camera_the_document_did_not_calibrate_is_left_out_and_named(
    booth: VirtualBooth, document: ExtrinsicsDocument, clean_capture: dict[str, object]
) -> None:
    recordings = clean_capture
    missing = booth.cameras[5].serial
    partial = document.model_copy(update={"cameras": [c for c in document.cameras if c.serial != missing]})
    fused = fuse_recordings(recordings, partial, partial.transforms())
    assert missing not in [scan.serial for scan in fused.scans] and len(fused.scans) == len(booth.cameras) - 1
    assert "not calibrated" in fused.skipped[missing]


def test_the_burst_median_keeps_pixels_valid_in_most_frames() -> None:
    frames = [np.array([[1000, 0, 65535]], np.uint16), np.array([[1002, 0, 1500]], np.uint16),
              np.array([[1004, 1700, 1500]], np.uint16)]
    np.testing.assert_array_equal(merged_depth_raw(frames), [[1002.0, 0.0, 1500.0]])
