"""Publishing: files before the commit, never half-published, the quality gate, rollback, diff."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.transforms import make_transform, random_transform
from service.exports import write_text_atomically
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import (
    GateMargins,
    GateVerdict,
    Publisher,
    PublishError,
    comparable_scores,
    current_decision,
    diff_documents,
    quality_gate,
    residual_scores,
)
from service.store import Store, StoreError, open_store

SERIALS = ("213622070101", "213622070102", "213622070103")
MARGINS = GateMargins(mm=1.0, deg=0.1)
PASSED = GateVerdict(True, ())


def make_document(rng: np.random.Generator, residual_mm: float = 1.0, residual_deg: float = 0.1,
                  serials: tuple[str, ...] = SERIALS) -> ExtrinsicsDocument:
    cameras = [
        CameraExtrinsics(serial=serial, row=1, col=index + 1,
                         T_reference_from_camera=(np.eye(4) if index == 0 else random_transform(rng)).tolist(),
                         residual_mm=residual_mm, residual_deg=residual_deg, observations=8)
        for index, serial in enumerate(serials)
    ]
    return ExtrinsicsDocument(created_at="2026-12-12T10:00:00Z", reference_camera=SERIALS[0], method="paper",
                              cameras=cameras)


@pytest.fixture
def store(tmp_path: Path) -> Store:
    opened = open_store(tmp_path / "booth.db")
    yield opened
    opened.close()


def test_the_first_version_becomes_current_and_its_file_is_complete_before_the_commit(
    store: Store, tmp_path: Path, rng: np.random.Generator
) -> None:
    seen_at_write: list[tuple[object, int]] = []
    reader = Store(store.path)  # another connection, as another process would read

    def spying_writer(path: Path, text: str) -> None:
        seen_at_write.append((reader.current(), len(reader.versions())))
        write_text_atomically(path, text)

    publisher = Publisher(store, tmp_path / "versions", writer=spying_writer)
    record = publisher.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True,
                               reason="first calibration", report={"note": "r"})

    assert seen_at_write == [(None, 0), (None, 0)]  # report and document written while nothing was committed
    current = publisher.current()
    assert current is not None and current.record.version == record.version == 1
    assert current.document.version == 1
    assert (tmp_path / "versions" / record.file).read_text() == current.text
    assert publisher.report(1)["note"] == "r"
    reader.close()


def test_a_failed_write_leaves_the_previous_version_current_and_nothing_half_written(
    store: Store, tmp_path: Path, rng: np.random.Generator
) -> None:
    versions = tmp_path / "versions"
    Publisher(store, versions).publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True,
                                       reason="first")

    def full_disk(path: Path, text: str) -> None:
        path.write_text(text[: len(text) // 2])  # a torn write, then the error
        raise OSError(28, "No space left on device")

    failing = Publisher(store, versions, writer=full_disk)
    with pytest.raises(PublishError, match="No space left"):
        failing.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True, reason="second")

    assert store.current().version == 1 and [v.version for v in store.versions()] == [1]
    assert sorted(p.name for p in versions.iterdir()) == ["extrinsics-v000001.json"]
    assert Publisher(store, versions).current().document.version == 1


def test_start_up_removes_the_temp_files_a_killed_publish_left_and_keeps_every_version(
    store: Store, tmp_path: Path, rng: np.random.Generator
) -> None:
    versions = tmp_path / "versions"
    publisher = Publisher(store, versions)
    publisher.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True, reason="first")
    stray = versions / ".extrinsics-v000002.json.k3j2x9"  # what write_text_atomically's temp file looks like
    stray.write_text("{")

    assert publisher.sweep_temp_files() == [stray]

    assert sorted(p.name for p in versions.iterdir()) == ["extrinsics-v000001.json"]
    assert publisher.current().document.version == 1


def test_a_vetoed_commit_rolls_back_the_version_and_removes_its_files(
    store: Store, tmp_path: Path, rng: np.random.Generator
) -> None:
    publisher = Publisher(store, tmp_path / "versions")

    def veto(connection: object, version: int) -> None:
        raise StoreError(f"job lost its lease; version {version} not published")

    with pytest.raises(StoreError, match="lost its lease"):
        publisher.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True, reason="x",
                          report={}, on_commit=veto)

    assert store.current() is None and store.versions() == []
    assert list((tmp_path / "versions").iterdir()) == []


def test_the_gate_wants_every_camera_and_none_worse_than_now_beyond_the_margin(rng: np.random.Generator) -> None:
    current = make_document(rng, residual_mm=1.0, residual_deg=0.10)
    within = make_document(rng, residual_mm=1.9, residual_deg=0.19)
    worse = make_document(rng, residual_mm=2.5, residual_deg=0.10)
    missing = make_document(rng, serials=SERIALS[:2])

    assert quality_gate(within, SERIALS, MARGINS, residual_scores(within), residual_scores(current)).passed
    verdict = quality_gate(worse, SERIALS, MARGINS, residual_scores(worse), residual_scores(current))
    assert not verdict.passed and len(verdict.reasons) == len(SERIALS)
    assert "2.50 mm against 1.00 mm now" in verdict.reasons[0]
    verdict = quality_gate(missing, SERIALS, MARGINS, residual_scores(missing), None)
    assert verdict.reasons == ("camera 213622070103 is not calibrated",)


def test_held_out_errors_are_compared_when_both_have_them_and_a_failed_verdict_fails(
    rng: np.random.Generator,
) -> None:
    def checked(document: ExtrinsicsDocument, heldout_mm: float, verdict: str = "ok") -> ExtrinsicsDocument:
        cameras = [c.model_copy(update={"heldout_mm": heldout_mm, "heldout_deg": 0.05, "verdict": verdict,
                                        "verdict_reason": "held-out positions disagree" if verdict == "failed"
                                        else ""}) for c in document.cameras]
        return document.model_copy(update={"cameras": cameras})

    current = checked(make_document(rng, residual_mm=5.0), heldout_mm=1.0)
    candidate = checked(make_document(rng, residual_mm=0.5), heldout_mm=2.5)
    unchecked = make_document(rng, residual_mm=0.5)

    scores, now = comparable_scores(candidate, current)
    assert now is not None and scores[SERIALS[1]].mm == 2.5  # held out, not the (better) residual
    assert not quality_gate(candidate, SERIALS, MARGINS, scores, now).passed
    assert comparable_scores(unchecked, current)[0][SERIALS[1]].mm == 0.5  # residuals when one lacks them
    failed = checked(make_document(rng), heldout_mm=1.0, verdict="failed")
    verdict = quality_gate(failed, SERIALS, MARGINS, *comparable_scores(failed, current))
    assert "verdict failed: held-out positions disagree" in verdict.reasons[0]


def test_who_becomes_current_first_always_later_only_through_the_gate_with_auto_publish() -> None:
    failed = GateVerdict(False, ("camera x is not calibrated",))

    assert current_decision(False, False, failed)[0]
    assert current_decision(True, True, PASSED) == (True, "passed the quality gate")
    assert not current_decision(True, True, failed)[0]
    assert "auto_publish is off" in current_decision(True, False, PASSED)[1]


def test_activating_an_older_version_rolls_back_but_never_to_a_damaged_file(
    store: Store, tmp_path: Path, rng: np.random.Generator
) -> None:
    publisher = Publisher(store, tmp_path / "versions")
    for reason in ("first", "second", "third"):
        publisher.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=True, reason=reason)

    publisher.activate(1, "rollback")
    assert store.current().version == 1 and store.current().reason == "rollback"

    damaged = tmp_path / "versions" / store.version(2).file
    damaged.write_text(damaged.read_text().replace("paper", "Paper"))
    with pytest.raises(PublishError, match="does not match its recorded SHA-256"):
        Publisher(store, tmp_path / "versions").activate(2, "bad idea")
    assert store.current().version == 1


def test_diff_reports_each_cameras_change_in_mm_and_deg(store: Store, tmp_path: Path,
                                                        rng: np.random.Generator) -> None:
    publisher = Publisher(store, tmp_path / "versions")
    before = make_document(rng)
    moved = before.model_copy(deep=True)
    bump = make_transform(Rotation.from_rotvec([0.0, np.radians(1.0), 0.0]), [0.0, 0.0, 0.0])
    pose = np.asarray(moved.cameras[2].T_reference_from_camera) @ bump
    pose[:3, 3] += [0.006, 0.008, 0.0]  # 10 mm
    moved.cameras[2] = moved.cameras[2].model_copy(update={"T_reference_from_camera": pose.tolist()})
    for document in (before, moved):
        publisher.publish(document, origin="calibrate", verdict=PASSED, make_current=True, reason="r")

    diff = diff_documents(publisher.load(1), publisher.load(2))

    changes = {change.serial: change for change in diff.cameras}
    assert changes[SERIALS[2]].translation_mm == pytest.approx(10.0)
    assert changes[SERIALS[2]].rotation_deg == pytest.approx(1.0)
    assert changes[SERIALS[1]].translation_mm == pytest.approx(0.0, abs=1e-9)
    assert diff.only_in_a == () and diff.only_in_b == ()
