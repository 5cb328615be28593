"""Nightly: the cron schedule (once per night across restarts, catch-up within grace), and two nights
on the quick virtual booth, one quiet and one after a camera was bumped by 1 cm and 1 deg: it
publishes exactly when it should, and records what it did and why."""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta, timezone
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.metrics import ground_truth_errors
from calibration.transforms import make_transform
from cameras.bag_writer import write_bag
from cameras.booth_config import booth_config_to_toml
from cameras.synth import booth_config_for
from cameras.virtual_booth import VirtualBooth, build_booth, load_scenario, render_recording
from service.app import create_app
from service.auth import create_token
from service.context import ServiceContext, build_context
from service.extrinsics_document import document_from_result
from service.nightly import (
    CronError,
    NightlyHandler,
    NightlyScheduler,
    due_slot,
    parse_cron,
    recalibrate_now,
    slot_key,
)
from service.pipeline import run_calibration
from service.publishing import GateVerdict
from service.settings import SettingsError, load_settings
from service.store import Role, Store, open_store
from service.worker import JobKind, JobOutcome
from tests.service.test_api import quick_recordings

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

QUICK_SEED = 11
PARKED = "h01-c1"  # the cube stays parked where the first capture of height 1 was
BUMPED = "213622070203"
BUMP_MM, BUMP_DEG = 10.0, 1.0
CALIBRATED_CACHE = "quick-calibrated-service"  # written by test_api: the same booth, captured and calibrated
LOCAL = timezone(timedelta(hours=1))
GRACE_S = 6 * 3600.0


# -- the schedule ---------------------------------------------------------------------------------


def test_the_default_cron_is_due_at_three_and_caught_up_within_the_grace_window() -> None:
    schedule = parse_cron("0 3 * * *")
    three = datetime(2026, 12, 13, 3, 0, tzinfo=LOCAL)

    assert due_slot(schedule, three, GRACE_S) == three
    assert due_slot(schedule, three + timedelta(hours=5, minutes=59), GRACE_S) == three
    assert due_slot(schedule, three + timedelta(hours=6, minutes=1), GRACE_S) is None
    assert due_slot(schedule, three - timedelta(minutes=1), GRACE_S) is None  # yesterday's is long past
    assert schedule.next(three) == three + timedelta(days=1)
    assert slot_key(three) == "2026-12-13T03:00"


def test_cron_fields_lists_ranges_steps_and_errors() -> None:
    weekdays = parse_cron("30 2,4 * * 1-5")
    saturday = datetime(2026, 12, 12, 12, 0, tzinfo=LOCAL)

    assert weekdays.previous(saturday) == datetime(2026, 12, 11, 4, 30, tzinfo=LOCAL)  # Friday
    assert parse_cron("*/15 * * * *").previous(saturday + timedelta(minutes=14)) == saturday
    with pytest.raises(CronError, match="hour"):
        parse_cron("0 25 * * *")
    with pytest.raises(CronError, match="5 fields"):
        parse_cron("0 3 * *")
    with pytest.raises(SettingsError, match="nightly_cron"):
        load_settings(nightly_cron="every night")


def test_names_of_days_and_macros_are_cron_too() -> None:
    monday = parse_cron("0 3 * * MON")
    daily = parse_cron("@daily")
    saturday = datetime(2026, 12, 12, 12, 0, tzinfo=LOCAL)

    assert monday.previous(saturday) == datetime(2026, 12, 7, 3, 0, tzinfo=LOCAL)
    assert monday.next(saturday) == datetime(2026, 12, 14, 3, 0, tzinfo=LOCAL)
    assert daily.previous(saturday) == datetime(2026, 12, 12, 0, 0, tzinfo=LOCAL)
    with pytest.raises(CronError, match="unknown macro"):
        parse_cron("@reboot")
    with pytest.raises(CronError, match="5 fields"):
        parse_cron("0 0 3 * * *")  # croniter would read a seconds field: not offered


@pytest.mark.parametrize(("expression", "day"), [
    ("30 2 * * *", date(2026, 3, 29)),  # spring: 02:00-03:00 does not exist
    ("30 2 * * *", date(2026, 10, 25)),  # autumn: 02:00-03:00 happens twice
    ("0 3 * * *", date(2026, 10, 25)),
    ("30 1 * * *", date(2026, 3, 29)),
])
def test_a_night_runs_exactly_once_on_both_daylight_saving_nights(tmp_path: Path, expression: str, day: date) -> None:
    zone = ZoneInfo("Europe/Berlin")
    store = open_store(tmp_path / "booth.db")
    started: list[str] = []

    def start(slot: str) -> str | None:
        if not store.claim_night(slot):
            return None
        started.append(slot)
        return slot

    start_utc = datetime.combine(day, datetime.min.time(), tzinfo=UTC) - timedelta(hours=2)
    minutes = iter(range(0, 8 * 60))  # the scheduler's clock every minute, 22:00 UTC the day before to 06:00
    scheduler = NightlyScheduler(parse_cron(expression), GRACE_S, store, start,
                                 clock=lambda: (start_utc + timedelta(minutes=next(minutes))).astimezone(zone))
    for _ in range(8 * 60):
        scheduler.tick()
    store.close()

    assert len(started) == 1 and started[0].startswith(day.isoformat()), started


def test_a_night_runs_exactly_once_across_restarts(tmp_path: Path) -> None:
    store = open_store(tmp_path / "booth.db")
    started: list[str] = []

    def start(slot: str) -> str | None:
        if not store.claim_night(slot):
            return None
        started.append(slot)
        return slot

    clock = iter([datetime(2026, 12, 13, 3, 0, 5, tzinfo=LOCAL), datetime(2026, 12, 13, 3, 1, tzinfo=LOCAL),
                  datetime(2026, 12, 13, 7, 0, tzinfo=LOCAL), datetime(2026, 12, 14, 3, 0, tzinfo=LOCAL)])
    first = NightlyScheduler(parse_cron("0 3 * * *"), GRACE_S, store, start, clock=lambda: next(clock))
    assert first.tick() == "2026-12-13T03:00"
    assert first.tick() is None
    restarted = NightlyScheduler(parse_cron("0 3 * * *"), GRACE_S, Store(store.path), start,
                                 clock=lambda: next(clock))
    assert restarted.tick() is None  # 07:00, same night: already done
    assert restarted.tick() == "2026-12-14T03:00"
    assert started == ["2026-12-13T03:00", "2026-12-14T03:00"]
    restarted.store.close()
    store.close()


# -- two nights on the virtual booth ---------------------------------------------------------------


def bumped(booth: VirtualBooth, serial: str) -> VirtualBooth:
    """The booth after someone bumped one camera: BUMP_MM sideways and BUMP_DEG about its y axis."""
    knock = make_transform(Rotation.from_rotvec([0.0, np.radians(BUMP_DEG), 0.0]), [BUMP_MM / 1000, 0.0, 0.0])
    return booth.with_camera_moved(serial, knock)


def render_parked_nights(out: Path) -> VirtualBooth:
    """A playback set of the parked cube: capture 1 of height 1 as on a quiet night, capture 2 after the bump."""
    booth = build_booth(load_scenario("quick"), QUICK_SEED)
    moved = bumped(booth, BUMPED)
    parked = booth.position(PARKED)
    (out / "h01-c1").mkdir(parents=True)
    (out / "h01-c2").mkdir()
    (out / "booth.toml").write_text(booth_config_to_toml(booth_config_for(booth)), encoding="utf-8")
    for index, camera in enumerate(booth.cameras):
        for night, scene in (("h01-c1", booth), ("h01-c2", moved)):
            rng = np.random.default_rng([QUICK_SEED, index, int(night[-1])])
            write_bag(out / night / f"{camera.serial}.bag", render_recording(scene, camera.serial, parked.name, rng))
    return moved


@dataclass
class Nights:
    context: ServiceContext
    recordings: Path
    moved: VirtualBooth
    quiet: object
    bumped: object


def _calibrated_full_session(context: ServiceContext, recordings: Path) -> None:
    """A full session of the quick booth and its calibration (the service's default method), current."""
    session = context.store.create_session("full", "the last full session")
    folder = context.settings.sessions_dir / session.folder
    shutil.copytree(recordings, folder, ignore=shutil.ignore_patterns("ground_truth.json"))
    for position in sorted(p.name for p in folder.iterdir() if p.is_dir()):
        context.store.add_position(session.id, position, int(position[1:3]), int(position[-1]),
                                   [{"serial": f.stem, "ok": True} for f in (folder / position).glob("*.bag")])
    run = run_calibration(folder, context.worker.config.method, workers=2)
    document = document_from_result(run.result, {"session": session.id})
    context.publisher.publish(document, origin="calibrate", verdict=GateVerdict(True, ()), make_current=True,
                              reason="first calibration", session_id=session.id)


@pytest.fixture(scope="module")
def nights(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Nights]:
    recordings = quick_recordings(tmp_path_factory)
    data = tmp_path_factory.mktemp("nightly")
    moved = render_parked_nights(data / "parked")
    cached = tmp_path_factory.getbasetemp() / CALIBRATED_CACHE  # test_api's data folder, if it ran first
    if cached.is_dir():
        shutil.copytree(cached, data / "service")
    settings = load_settings(data_dir=data / "service", playback_dir=data / "parked", nightly_cron="", workers=2)
    context = build_context(settings)
    context.worker.warm_up()
    context.backend.open()
    if context.store.current() is None:
        _calibrated_full_session(context, recordings)
    when = datetime(2026, 12, 13, 3, 0, tzinfo=LOCAL)
    quiet = recalibrate_now(context, when, None)
    bumped_night = recalibrate_now(context, when + timedelta(days=1), None)
    yield Nights(context, recordings, moved, quiet, bumped_night)
    context.close()


def test_a_quiet_night_measures_every_camera_and_changes_nothing(nights: Nights) -> None:
    night = nights.quiet

    assert night.status == "succeeded" and night.action == "none" and night.version is None
    assert "no camera drifted significantly beyond 5 mm / 0.5 deg" in night.reason
    measured = [d for d in night.details["drift"] if d["mm"] is not None]
    assert len(measured) == 12 and max(d["mm"] for d in measured) < 5.0  # every camera is checked
    for camera in measured:  # each with its uncertainty, which explains a quiet night's disagreement
        assert camera["sigma_mm"] > 0 and camera["sigma_deg"] > 0
        assert camera["significance"] < night.details["thresholds"]["significance"]
    assert night.details["moved"] == []
    assert nights.bumped.version == 2  # the quiet night made no version: v2 came the night after
    assert len(nights.context.store.positions(night.session_id)) == 1


def test_a_bumped_camera_is_found_recalibrated_and_published(nights: Nights) -> None:
    night, context = nights.bumped, nights.context

    assert night.status == "succeeded" and night.action == "recalibrated and published", night.reason
    assert night.details["moved"] == [BUMPED] and night.details["relocated"] == [BUMPED]
    drift = {d["serial"]: d for d in night.details["drift"]}
    assert drift[BUMPED]["mm"] > 10.0 and drift[BUMPED]["deg"] > 0.5
    assert drift[BUMPED]["significance"] > night.details["thresholds"]["significance"]
    current = context.publisher.current()
    assert current.record.version == night.version == 2 and current.record.origin == "nightly"
    truth = {c.serial: nights.moved.reference_from_camera(c.serial) for c in nights.moved.cameras}
    reference = current.document.reference_camera
    before = ground_truth_errors(context.publisher.load(1).document.transforms(), truth, reference)
    after = ground_truth_errors(current.document.transforms(), truth, reference)
    assert before.camera(BUMPED).rotation_deg > 0.9
    assert after.camera(BUMPED).rotation_deg < 0.5 and after.camera(BUMPED).translation_mm < 8.0
    assert after.max_rotation_deg < 0.5
    histograms = json.loads(context.publisher.view(2, "residuals").text)
    assert {c["serial"] for c in histograms["cameras"]} >= {BUMPED} and histograms["bin_edges_mm"]
    assert json.loads(context.publisher.view(2, "cloud").text)["positions"]


def test_what_each_night_did_is_visible_in_the_api(nights: Nights) -> None:
    store = open_store(nights.context.settings.database_path)
    token = create_token(store, Role.OPERATOR)[1]
    store.close()
    app = create_app(nights.context.settings, context_factory=lambda: build_context(
        nights.context.settings, nights.context.backend), start_worker=False, start_scheduler=False)
    with TestClient(app) as client:
        runs = client.get("/api/nightly", headers={"Authorization": f"Bearer {token}"}).json()

    assert [run["action"] for run in runs["data"]] == ["recalibrated and published", "none"]
    assert runs["data"][0]["details"]["moved"] == [BUMPED]


def test_a_candidate_that_fails_the_gate_is_stored_but_not_published(nights: Nights) -> None:
    context = nights.context
    current = context.publisher.current()
    incomplete = current.document.model_copy(update={"cameras": current.document.cameras[:-1]})
    scores = {c.serial: {"mm": 0.5, "deg": 0.1} for c in current.document.cameras}
    outcome = JobOutcome(incomplete.model_dump_json(), {}, {
        "moved": [BUMPED], "booth": [c.serial for c in current.document.cameras],
        "scores": {"current": scores, "candidate": scores},
    })
    assert context.store.claim_night("gate test")
    context.store.enqueue_job(JobKind.NIGHTLY, None, "paper", {"slot": "gate test"})
    job = context.worker.claim()
    assert job is not None

    NightlyHandler().finish(job, outcome, context.worker)

    night = context.store.night("gate test")
    assert night.action == "recalibrated, not published" and "is not calibrated" in night.reason
    assert context.store.current().version == current.record.version
    assert not context.store.version(night.version).gate_passed
