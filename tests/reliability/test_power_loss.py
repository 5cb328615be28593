"""Power loss: SIGKILL the service at random points during captures, calibration jobs and publishing,
again and again; after every kill the data folder, reopened with the service's start-up recovery,
is whole: SQLite's integrity check passes; before recovery every visible position folder holds only
complete recordings (no temp file, no half capture a recording-set reader could see); after it every
capture is recorded in the store with all its files complete or is absent; every version file
matches its recorded SHA-256 and the current one loads; no job is left running; every capture that
started has an end event. Nothing acknowledged before a kill (a recorded capture, a version, the
current pointer's existence) is lost or changed by a later one.

The service runs in a child forked from a zygote: a subprocess that imported the service and
rendered the booth's frames once, so a restart costs milliseconds instead of a fresh interpreter's
seconds. The child runs the real code on real files and SQLite: ``build_context`` (store, publisher,
worker, capture desk), ``CaptureDesk.capture``, the worker's claim, job entry point and finish (a
precomputed calibration published through ``CalibrateHandler.finish`` and the Publisher), and a few
real calibration jobs in the real job process. For each kill the parent picks a phase, waits until
the child is in it, kills the child's process group after a random share of that phase's measured
duration, reads where the kill landed, runs ``service.context.recover`` and checks everything.

The default suite runs a short loop; ``-m reliability`` runs 200+ kills.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import random
import select
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import IO, Any, NoReturn

import numpy as np
import pytest
from rosbags.rosbag1 import Reader, ReaderError

import cameras.capture
from cameras.booth_config import BOOTH_FILE
from cameras.capture import INCOMPLETE_SUFFIX, POSITION_NAME, TEMP_SUFFIX
from cameras.interface import SimulatedBooth
from cameras.observation_cache import CACHE_SUFFIX
from cameras.recording import DeviceInfo, Recording
from cameras.recording_set import GROUND_TRUTH_FILE
from cameras.virtual_backend import VirtualBackend
from service.context import ServiceContext, build_context, recover
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import GateVerdict, Publisher
from service.settings import Settings, load_settings
from service.store import JobStatus, Store
from service.worker import CalibrateHandler, JobContext, JobOutcome, JobSpec, enqueue_calibration, run_in_job_process
from tests.service.test_api import quick_recordings
from tests.service.test_worker import group_members

REPO = Path(__file__).resolve().parents[2]
SCENARIO, SEED = "quick", 11  # the booth of tests/service (12 cameras, 424 x 240)
FRAMES = 1  # frames per capture: the kills are about files and rows, not images
HEIGHTS = (1, 2, 3, 4)
CALIBRATION_POSITIONS = ("h01-c1", "h03-c1")  # the real calibration's session: two heights, 24 recordings
PRECOMPUTED = "precomputed"  # the job kind whose calibration is done in advance
REPLAYED_CAPTURES = 1000  # captures per height the replay booth can serve in one child's life
CHILD_LIFE_S = 300.0  # a child that was never killed exits (and fails the test) after this
PHASE_WAIT_S = 120.0  # bounded wait for the child to reach the phase to kill it in
ZYGOTE_WAIT_S = 120.0  # bounded wait for the zygote's answers (start-up renders the booth once)
POLL_S = 0.0005  # how often the parent looks at the child's phase (publishing takes milliseconds)
SETTLE_S = 30.0  # bounded wait for the killed group's processes to disappear
DEFAULT_KILLS, DEFAULT_REAL_CALIBRATIONS = 7, 1  # each phase once
RELIABILITY_KILLS, RELIABILITY_REAL_CALIBRATIONS = 210, 6
THREADS_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # a zygote forks: keep it single-threaded


class Phase(IntEnum):
    """Where the child is: what the parent aims at and records each kill under."""

    OTHER = 0  # starting, queueing, between operations
    CAPTURE = 1  # CaptureDesk.capture until its folder is placed: events, burst, writes, summaries
    CAPTURE_RECORDING = 2  # the rest of it: renaming the staging folder into place, recording it in the store
    CALIBRATION_JOB = 3  # a precomputed calibration job: claim and the job's run
    REAL_CALIBRATION_JOB = 4  # a real calibration job: claim, then the job process's run
    PUBLISH = 5  # Worker.finish: the quality gate, the version files, the commit


INITIAL_DURATION_S = {Phase.CAPTURE: 1.5, Phase.CAPTURE_RECORDING: 0.03, Phase.CALIBRATION_JOB: 0.02,
                      Phase.REAL_CALIBRATION_JOB: 15.0, Phase.PUBLISH: 0.03}  # until the child has measured them
OPERATION_OF = {Phase.CAPTURE: "capture", Phase.CAPTURE_RECORDING: "capture", Phase.CALIBRATION_JOB: "job",
                Phase.PUBLISH: "job", Phase.REAL_CALIBRATION_JOB: "calibrate"}


class PhaseBoard:
    """A shared file the child writes its phase, each phase's last duration (s) and how many times
    it completed into; the parent reads it, even after the kill (the page cache keeps it)."""

    HEADER = struct.Struct("<q")
    SLOT = struct.Struct("<dq")  # last duration s, completions
    SIZE = HEADER.size + SLOT.size * len(Phase)

    def __init__(self, path: Path) -> None:
        self.path = path
        self._begun: list[tuple[Phase, float]] = []  # in the child: the parts of the phase it is in
        if not path.exists():
            path.write_bytes(bytes(self.SIZE))
        self._file = path.open("r+b")
        self._map = mmap.mmap(self._file.fileno(), self.SIZE)

    def close(self) -> None:
        self._map.close()
        self._file.close()

    @property
    def phase(self) -> Phase:
        return Phase(self.HEADER.unpack_from(self._map, 0)[0])

    def duration_s(self, phase: Phase) -> float:
        return self.SLOT.unpack_from(self._map, self._slot(phase))[0] or INITIAL_DURATION_S[phase]

    def completions(self, phase: Phase) -> int:
        return self.SLOT.unpack_from(self._map, self._slot(phase))[1]

    def reset(self) -> None:
        """Phase OTHER and no completions (durations are kept: they estimate the next child's)."""
        self.HEADER.pack_into(self._map, 0, Phase.OTHER)
        for phase in Phase:
            self.SLOT.pack_into(self._map, self._slot(phase), self.SLOT.unpack_from(self._map, self._slot(phase))[0], 0)

    @contextlib.contextmanager
    def entered(self, phase: Phase) -> Iterator[None]:
        """The child is in ``phase`` (and in the parts :meth:`begin` marks) while this lasts."""
        self._begun = [(phase, time.monotonic())]
        self.HEADER.pack_into(self._map, 0, phase)
        yield
        self.HEADER.pack_into(self._map, 0, Phase.OTHER)
        ended = time.monotonic()
        starts = [started for _, started in self._begun[1:]] + [ended]
        for (part, started), until in zip(self._begun, starts, strict=True):
            self.SLOT.pack_into(self._map, self._slot(part), until - started, self.completions(part) + 1)

    def begin(self, phase: Phase) -> None:
        """The phase entered last goes on as ``phase`` until it ends."""
        self._begun.append((phase, time.monotonic()))
        self.HEADER.pack_into(self._map, 0, phase)

    def _slot(self, phase: Phase) -> int:
        return self.HEADER.size + self.SLOT.size * phase


# --------------------------------------------------------------------------------------------
# The service in the child


class ReplayBooth(SimulatedBooth):
    """The quick virtual booth's cameras serving one rendered burst for every capture, so a capture
    costs the service's own work (summaries, durable writes, placing, recording), not rendering."""

    name = "virtual"

    def __init__(self, virtual: VirtualBackend, recordings: dict[str, Recording]) -> None:
        super().__init__(virtual.booth)
        self._recordings = recordings

    def _devices(self) -> dict[str, DeviceInfo]:
        return {serial: recording.device for serial, recording in self._recordings.items()}

    def _captures_of(self, height: int) -> tuple[str, ...]:
        return tuple(f"h{height:02d}-c{capture}" for capture in range(1, REPLAYED_CAPTURES + 1))

    def _produce(self, source: str, serials: Any, frames: int, burst: int) -> Iterator[tuple[str, Recording]]:
        for serial in serials:
            yield serial, self._recordings[serial]


class PrecomputedCalibration(CalibrateHandler):
    """A calibration job whose document was computed in advance (in the job's params): its run
    reports stages and progress like a real one; its finish is the real gate and publish."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        context.stage("features")
        for done in range(1, 4):
            context.progress("features", done, 3)
        context.stage("publishing")
        document = ExtrinsicsDocument.model_validate_json(spec.job.params["document"])
        return JobOutcome(document.model_dump_json(), {"method": "precomputed"},
                          {"booth": [camera.serial for camera in document.cameras]})


def truth_document(virtual: VirtualBackend, shift_mm: float) -> ExtrinsicsDocument:
    """The booth's exact poses, the last camera moved by ``shift_mm`` along x (so versions differ)."""
    truth = virtual.ground_truth()
    poses: dict[str, list[list[float]]] = truth["T_reference_from_camera"]  # type: ignore[assignment]
    cameras = []
    for r, row in enumerate(virtual.booth.rows, 1):
        for c, serial in enumerate(row, 1):
            pose = np.asarray(poses[serial], dtype=np.float64)
            if serial == virtual.booth.serials[-1]:
                pose[0, 3] += shift_mm / 1000
            cameras.append(CameraExtrinsics(serial=serial, row=r, col=c, T_reference_from_camera=pose.tolist(),
                                            residual_mm=0.5, residual_deg=0.05, observations=1))
    return ExtrinsicsDocument(created_at="2026-12-12T03:00:00Z", reference_camera=str(truth["reference_camera"]),
                              method="precomputed", cameras=cameras)


def service_settings(data: Path) -> Settings:
    return load_settings(data_dir=data, nightly_cron="", min_free_bytes=0, workers=2)


def _capture(context: ServiceContext, command: dict[str, Any], board: PhaseBoard, rng: random.Random,
             virtual: VirtualBackend) -> None:
    with board.entered(Phase.CAPTURE):
        context.desk.capture(command["session"], rng.choice(HEIGHTS))


def _precomputed_job(context: ServiceContext, command: dict[str, Any], board: PhaseBoard, rng: random.Random,
                     virtual: VirtualBackend) -> None:
    document = truth_document(virtual, rng.uniform(0.0, 0.5)).model_dump_json()
    context.store.enqueue_job(PRECOMPUTED, command["session"], "paper", {"document": document})
    worker = context.worker
    with board.entered(Phase.CALIBRATION_JOB):
        job = worker.claim()
        assert job is not None
        result = run_in_job_process(worker.handlers[job.kind], worker.spec(job))  # the job process's entry point
    with board.entered(Phase.PUBLISH):
        ended = worker.finish(job, result)
    assert ended.status == JobStatus.SUCCEEDED, ended.error


def _real_calibration(context: ServiceContext, command: dict[str, Any], board: PhaseBoard, rng: random.Random,
                      virtual: VirtualBackend) -> None:
    enqueue_calibration(context.store, command["calibration_session"], "paper")
    worker = context.worker
    with board.entered(Phase.REAL_CALIBRATION_JOB):
        job = worker.claim()
        assert job is not None
        result: Any
        try:
            result = worker.submit(job).result()  # the real job process
        except Exception as error:
            result = error
    with board.entered(Phase.PUBLISH):
        worker.finish(job, result)


OPERATIONS: dict[str, Callable[..., None]] = {"capture": _capture, "job": _precomputed_job,
                                              "calibrate": _real_calibration}


def serve(command: dict[str, Any], virtual: VirtualBackend, recordings: dict[str, Recording]) -> None:
    """The child: the service composed as at start-up (recovery is the parent's), then one kind of
    operation in a loop until it is killed."""
    board = PhaseBoard(Path(command["board"]))
    place_position = cameras.capture.place_position

    def placing(staging: Path, session: Path, height: int) -> Path:
        board.begin(Phase.CAPTURE_RECORDING)  # from here on the capture is renamed into place and recorded
        return place_position(staging, session, height)

    cameras.capture.place_position = placing
    context = build_context(service_settings(Path(command["data"])), ReplayBooth(virtual, recordings))
    context.backend.open()
    context.worker.handlers[PRECOMPUTED] = PrecomputedCalibration()
    rng = random.Random(command["seed"])
    operation = OPERATIONS[command["operation"]]
    deadline = time.monotonic() + CHILD_LIFE_S
    while time.monotonic() < deadline:
        operation(context, command, board, rng, virtual)


def _child(command: dict[str, Any], virtual: VirtualBackend, recordings: dict[str, Recording]) -> NoReturn:
    code = 1
    try:
        os.setpgid(0, 0)  # its own process group: one killpg takes it, its job process and their workers
        quiet = os.open(os.devnull, os.O_RDWR)
        os.dup2(quiet, 0)
        os.dup2(quiet, 1)  # the zygote's stdout is its protocol
        serve(command, virtual, recordings)
        print("the child was never killed", file=sys.stderr)
    except BaseException:
        traceback.print_exc()
    finally:
        os._exit(code)


def zygote() -> None:
    """Subprocess entry point: render the booth's burst once, then for each command line on stdin
    fork a child in its own process group, print its pid, reap it and print its wait status."""
    virtual = VirtualBackend(SCENARIO, seed=SEED)
    virtual.open()
    recordings = {}
    for result in virtual.capture(HEIGHTS[0], FRAMES).results:
        assert result.recording is not None, result.error
        recordings[result.serial] = result.recording
    print("ready", flush=True)
    for line in sys.stdin:
        command = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(command, virtual, recordings)
        with contextlib.suppress(OSError):
            os.setpgid(pid, pid)  # also here, so the group exists before the parent hears the pid
        print(pid, flush=True)
        print(os.waitpid(pid, 0)[1], flush=True)


# --------------------------------------------------------------------------------------------
# The parent: the zygote, the kills, the checks


class Zygote:
    """The forking subprocess; its stderr (and its children's) goes to ``log``."""

    def __init__(self, log: Path) -> None:
        self.log = log
        self._log_file = log.open("wb")
        code = "from tests.reliability.test_power_loss import zygote; zygote()"
        self.process = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=self._log_file,
                                        env={**os.environ, **THREADS_ENV}, start_new_session=True)
        assert self._line(ZYGOTE_WAIT_S) == "ready"

    def fork(self, command: dict[str, Any]) -> int:
        stdin = self.process.stdin
        assert stdin is not None
        stdin.write((json.dumps(command) + "\n").encode())
        stdin.flush()
        return int(self._line(ZYGOTE_WAIT_S))

    def ended(self) -> bool:
        """Whether the zygote has reported its child's end (without waiting)."""
        stdout = self.process.stdout
        assert stdout is not None
        return bool(select.select([stdout], [], [], 0)[0])

    def wait_status(self) -> int:
        return int(self._line(ZYGOTE_WAIT_S))

    def tail(self) -> str:
        self._log_file.flush()
        return self.log.read_text(errors="replace")[-4000:]

    def close(self) -> None:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.close()  # the zygote's loop ends
        try:
            self.process.wait(ZYGOTE_WAIT_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()
        self.process.stdout.close()
        self._log_file.close()

    def _line(self, timeout_s: float) -> str:
        stdout: IO[bytes] | None = self.process.stdout
        assert stdout is not None
        if not select.select([stdout], [], [], timeout_s)[0]:
            raise AssertionError(f"the zygote did not answer within {timeout_s} s:\n{self.tail()}")
        line = stdout.readline().decode().strip()
        assert line, f"the zygote exited:\n{self.tail()}"
        return line


@dataclass
class Ledger:
    """What the data folder held after earlier kills: it must survive every later one."""

    verified: dict[Path, tuple[int, int]] = field(default_factory=dict)  # complete recording -> (size, mtime ns)
    files: dict[Path, tuple[int, int]] = field(default_factory=dict)  # those of recorded captures
    positions: dict[tuple[int, str], frozenset[str]] = field(default_factory=dict)  # recorded -> its files
    versions: dict[int, str] = field(default_factory=dict)  # version -> SHA-256
    recovered: Counter[str] = field(default_factory=Counter)  # what start-up recovery repaired
    kills: Counter[str] = field(default_factory=Counter)  # where the kills landed
    completed: Counter[str] = field(default_factory=Counter)  # operations the children finished


def _complete_recording(path: Path, ledger: Ledger) -> None:
    """The recording at ``path`` is whole (its bag index reads); each version of a file is read once."""
    stat = path.stat()
    if ledger.verified.get(path) == (stat.st_size, stat.st_mtime_ns):
        return
    try:
        with Reader(path) as bag:
            assert bag.message_count > 0, f"{path}: an empty recording"
    except ReaderError as error:
        raise AssertionError(f"{path}: an incomplete recording is visible: {error}") from error
    ledger.verified[path] = (stat.st_size, stat.st_mtime_ns)


def _visible_positions(folder: Path) -> dict[str, set[str]]:
    return {p.name: {f.name for f in p.iterdir()} for p in folder.iterdir()
            if p.is_dir() and POSITION_NAME.fullmatch(p.name)}


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def check_before_recovery(data: Path, ledger: Ledger) -> None:
    """What a reader finds right after the kill: an intact database, only complete recordings."""
    connection = sqlite3.connect(data / "booth.db")
    try:
        assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        connection.close()
    for session in sorted((data / "sessions").iterdir()):
        for name, files in _visible_positions(session).items():
            for file in files:
                assert file.endswith((".bag", CACHE_SUFFIX)) and not file.startswith("."), \
                    f"{session.name}/{name}/{file} is visible"
                if file.endswith(".bag"):  # a kept extraction is advisory: one that cannot be read is a miss
                    _complete_recording(session / name / file, ledger)
        for name in _hidden(session):
            assert name.endswith((INCOMPLETE_SUFFIX, TEMP_SUFFIX)), f"{session.name}/{name}: unexpected"


def _repairs_due(context: ServiceContext, data: Path) -> Counter[str]:
    """What start-up recovery has to repair after this kill (counted before it runs)."""
    due: Counter[str] = Counter()
    due["running jobs to fail"] = len(context.store.jobs(JobStatus.RUNNING))
    for session in context.store.sessions():
        recorded = {p.name for p in context.store.positions(session.id)}
        folder = data / "sessions" / session.folder
        due["unrecorded position folders to discard"] += len(set(_visible_positions(folder)) - recorded)
        due["hidden leftovers to sweep"] += len(_hidden(folder))
    due["captures without an end event to end"] = sum(1 for balance in _capture_balance(context.store).values()
                                                      if balance)
    return due


def _capture_balance(store: Store) -> Counter[str]:
    """Per capture id: starts minus ends (0 when the capture has ended)."""
    balance: Counter[str] = Counter()
    for event in store.events_after(0, 1_000_000):
        if event.kind == "capture" and "capture_id" in event.data:
            balance[event.data["capture_id"]] += 1 if event.data["status"] == "running" else -1
    return balance


def check_after_recovery(context: ServiceContext, data: Path, ledger: Ledger) -> None:
    """The store and the folders agree, versions verify, nothing runs, every capture ended, and
    everything the ledger knew is still there, unchanged."""
    store, publisher = context.store, Publisher(context.store, data / "versions")
    assert store.jobs(JobStatus.RUNNING) == []
    for session in store.sessions():
        folder = data / "sessions" / session.folder
        recorded = {p.name: p for p in store.positions(session.id)}
        on_disk = _visible_positions(folder)
        recordings = {name: {f for f in files if not f.endswith(CACHE_SUFFIX)} for name, files in on_disk.items()}
        assert set(on_disk) == set(recorded), f"session {session.id}: folders {sorted(on_disk)} vs store"
        assert _hidden(folder) == [], f"session {session.id}: recovery left {_hidden(folder)}"
        for name, position in recorded.items():
            expected = {c["file"].split("/")[-1] for c in position.cameras if c["ok"]}
            assert recordings[name] == expected, f"session {session.id} {name}: files differ from the store's record"
            kept = {file.removesuffix(CACHE_SUFFIX) + ".bag" for file in on_disk[name] - recordings[name]}
            assert kept <= expected, f"session {session.id} {name}: kept extractions without a recording"
            ledger.positions[(session.id, name)] = frozenset(expected)
            for file in expected:
                path = folder / name / file
                stat = path.stat()
                assert ledger.verified.get(path) == (stat.st_size, stat.st_mtime_ns), f"{path}: not verified whole"
                assert ledger.files.setdefault(path, ledger.verified[path]) == ledger.verified[path], \
                    f"{path}: a stored recording changed"
        for (session_id, name), files in ledger.positions.items():
            if session_id == session.id:
                assert name in recorded and recordings[name] == files, f"session {session_id} {name} was lost"
    assert _hidden(data / "versions") == [], f"recovery left {_hidden(data / 'versions')} in versions/"
    versions = {record.version: record.sha256 for record in store.versions()}
    assert all(versions.get(v) == sha for v, sha in ledger.versions.items()), "a stored version changed"
    for version in versions:
        publisher.load(version)  # the file exists, parses and matches its SHA-256
    ledger.versions = versions
    current = publisher.current()
    assert current is not None and current.document.version == current.record.version
    assert set(_capture_balance(store).values()) <= {0}, "a capture started and did not end exactly once"


def prepare(data: Path, recordings: Path) -> dict[str, int]:
    """The data folder before the first kill: a session to capture into, a captured session to
    calibrate, a current version. Returns the sessions' ids."""
    virtual = VirtualBackend(SCENARIO, seed=SEED)
    context = build_context(service_settings(data), virtual)
    try:
        power = context.desk.create_session("full", "power loss")
        calibration = context.store.create_session("full", "calibrate under kills")
        folder = data / "sessions" / calibration.folder
        folder.mkdir(parents=True)
        for name in (BOOTH_FILE, GROUND_TRUTH_FILE):
            shutil.copy(recordings / name, folder / name)
        for name in CALIBRATION_POSITIONS:
            shutil.copytree(recordings / name, folder / name)
            cameras = [{"serial": path.stem, "ok": True, "file": f"{name}/{path.name}"}
                       for path in sorted((folder / name).glob("*.bag"))]
            context.store.add_position(calibration.id, name, int(name[1:3]), int(name.rsplit("-c", 1)[1]), cameras)
        context.publisher.publish(truth_document(virtual, 0.0), origin="calibrate", verdict=GateVerdict(True, ()),
                                  make_current=True, reason="first calibration")
    finally:
        context.close()
    return {"session": power.id, "calibration_session": calibration.id}


def kill_plan(kills: int, real_calibrations: int, rng: random.Random) -> list[Phase]:
    """Which phase each kill aims at: captures, precomputed jobs and publishes in turn, with the real
    calibrations spread among them."""
    cycle = (Phase.CAPTURE, Phase.PUBLISH, Phase.CALIBRATION_JOB, Phase.CAPTURE_RECORDING, Phase.PUBLISH,
             Phase.CALIBRATION_JOB)
    plan = [cycle[i % len(cycle)] for i in range(kills - real_calibrations)]
    for _ in range(real_calibrations):
        plan.insert(rng.randrange(len(plan) + 1), Phase.REAL_CALIBRATION_JOB)
    return plan


def _wait_for(zygote: Zygote, reached: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + PHASE_WAIT_S
    while not reached():
        assert not zygote.ended(), f"the child ended on its own:\n{zygote.tail()}"
        assert time.monotonic() < deadline, f"the child never {what}:\n{zygote.tail()}"
        time.sleep(POLL_S)


def kill_once(zygote: Zygote, board: PhaseBoard, command: dict[str, Any], target: Phase,
              rng: random.Random, measure: bool) -> Phase:
    """Start a child on ``command``, wait until it is in ``target`` (with ``measure``: after it went
    through it once, so its duration is known), kill its process group after a random share of that
    phase's duration; where the kill landed."""
    board.reset()
    pid = zygote.fork(command)
    if measure:
        _wait_for(zygote, lambda: board.completions(target) > 0, f"completed {target.name}")
    _wait_for(zygote, lambda: board.phase == target, f"reached {target.name}")
    time.sleep(rng.uniform(0.0, board.duration_s(target)))
    os.killpg(pid, signal.SIGKILL)
    status = zygote.wait_status()
    landed = board.phase
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, \
        f"the child exited with status {status} before the kill:\n{zygote.tail()}"
    deadline = time.monotonic() + SETTLE_S
    while group_members(pid):
        assert time.monotonic() < deadline, "processes of the killed service survived"
        time.sleep(POLL_S * 100)
    return landed


def power_loss_loop(tmp_path: Path, recordings: Path, kills: int, real_calibrations: int) -> Ledger:
    data = tmp_path / "data"
    sessions = prepare(data, recordings)
    ledger = Ledger()
    rng = random.Random(20261212)
    board = PhaseBoard(tmp_path / "phase.board")
    zygote = Zygote(tmp_path / "zygote.log")
    parent_backend = VirtualBackend(SCENARIO, seed=SEED)  # only its booth: recovery never captures
    try:
        measured: set[Phase] = {Phase.REAL_CALIBRATION_JOB}  # long enough to hit without measuring it
        for index, target in enumerate(kill_plan(kills, real_calibrations, rng)):
            command = {"data": str(data), "board": str(board.path), "seed": index,
                       "operation": OPERATION_OF[target], **sessions}
            landed = kill_once(zygote, board, command, target, rng, measure=target not in measured)
            measured.add(target)
            ledger.kills[landed.name.lower()] += 1
            for phase in Phase:
                ledger.completed[phase.name.lower()] += board.completions(phase)
            check_before_recovery(data, ledger)
            context = build_context(service_settings(data), parent_backend)
            try:
                ledger.recovered.update(_repairs_due(context, data))
                recover(context)  # what the service runs at start-up
                check_after_recovery(context, data, ledger)
                for job in context.store.jobs(JobStatus.QUEUED):
                    context.store.request_cancel(job.id)  # the operator drops what the killed service queued
            finally:
                context.close()
    finally:
        zygote.close()
        board.close()
    return ledger


def _report(ledger: Ledger, elapsed_s: float) -> str:
    return (f"{sum(ledger.kills.values())} kills in {elapsed_s:.1f} s; landed in {dict(ledger.kills)}; "
            f"completed {dict(ledger.completed)}; recovery {dict(ledger.recovered)}; "
            f"{len(ledger.positions)} captures and {len(ledger.versions)} versions kept")


def _run(tmp_path: Path, tmp_path_factory: pytest.TempPathFactory, kills: int, real_calibrations: int) -> None:
    started = time.monotonic()
    ledger = power_loss_loop(tmp_path, quick_recordings(tmp_path_factory), kills, real_calibrations)
    print(f"\npower loss: {_report(ledger, time.monotonic() - started)}")
    assert sum(ledger.kills.values()) == kills
    for phase in ("capture", "capture_recording", "calibration_job", "publish"):
        assert ledger.kills[phase] >= kills // 12, f"too few kills landed in {phase}: {_report(ledger, 0.0)}"
    assert ledger.completed["capture"] > 0 and ledger.completed["publish"] > 0  # the service kept working


def test_sigkill_during_captures_jobs_and_publishing_leaves_a_whole_data_folder(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    _run(tmp_path, tmp_path_factory, DEFAULT_KILLS, DEFAULT_REAL_CALIBRATIONS)


@pytest.mark.reliability
def test_two_hundred_sigkills_leave_a_whole_data_folder(tmp_path: Path,
                                                        tmp_path_factory: pytest.TempPathFactory) -> None:
    _run(tmp_path, tmp_path_factory, RELIABILITY_KILLS, RELIABILITY_REAL_CALIBRATIONS)
