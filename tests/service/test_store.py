"""The store: WAL + synchronous=FULL, versioned migrations, atomic job claims, leases, nights."""

from __future__ import annotations

import multiprocessing
import sqlite3
import threading
from pathlib import Path

import pytest

from service.store import (
    MIGRATIONS,
    ConflictError,
    IdempotentRequest,
    JobStatus,
    NotFoundError,
    Role,
    Store,
    StoreError,
    open_store,
)

SYNCHRONOUS_FULL = 2  # PRAGMA synchronous reports FULL as 2
CLAIMERS = 4
OPENERS = 6
JOBS = 40


@pytest.fixture
def store(tmp_path: Path) -> Store:
    opened = open_store(tmp_path / "booth.db")
    yield opened
    opened.close()


def test_a_new_database_is_migrated_to_the_latest_schema_in_wal_with_full_sync(store: Store) -> None:
    connection = store.connection()

    assert store.schema_version() == len(MIGRATIONS)
    assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert connection.execute("PRAGMA synchronous").fetchone()[0] == SYNCHRONOUS_FULL
    assert connection.execute("PRAGMA foreign_keys").fetchone()[0] == 1


def test_reopening_is_a_no_op_and_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "booth.db"
    first = open_store(path)
    first.create_session("full", "kept")
    first.close()

    again = open_store(path)
    assert [s.name for s in again.sessions()] == ["kept"]
    again.connection().execute(f"PRAGMA user_version = {len(MIGRATIONS) + 1}")
    again.close()

    with pytest.raises(StoreError, match="newer than this program knows"):
        open_store(path)


def _open_and_add_token(path: Path, index: int) -> None:
    store = open_store(path)
    store.add_token(f"id{index}", Role.READER, f"hash{index}")
    store.close()


def test_processes_creating_a_new_database_at_once_migrate_it_once(tmp_path: Path) -> None:
    path = tmp_path / "booth.db"
    context = multiprocessing.get_context("spawn")
    processes = [context.Process(target=_open_and_add_token, args=(path, i)) for i in range(OPENERS)]
    for process in processes:
        process.start()
    for process in processes:
        process.join(timeout=60)

    assert [p.exitcode for p in processes] == [0] * OPENERS
    store = open_store(path)
    assert store.schema_version() == len(MIGRATIONS)
    assert sorted(t.id for t in store.tokens()) == sorted(f"id{i}" for i in range(OPENERS))
    store.close()


def test_every_queued_job_is_claimed_exactly_once_by_concurrent_claimers(store: Store) -> None:
    for _ in range(JOBS):
        store.enqueue_job("calibrate", None, "paper")
    claimed: list[list[int]] = [[] for _ in range(CLAIMERS)]

    def claim_all(index: int) -> None:
        own = Store(store.path)  # its own connection, as another process would have
        while (job := own.claim_job(f"lease-{index}")) is not None:
            claimed[index].append(job.id)
        own.close()

    threads = [threading.Thread(target=claim_all, args=(i,)) for i in range(CLAIMERS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()

    ids = sorted(job_id for ids in claimed for job_id in ids)
    assert ids == list(range(1, JOBS + 1))
    assert all(job.status == JobStatus.RUNNING for job in store.jobs())


def test_only_the_lease_holder_finishes_a_job_and_recovery_fails_running_jobs(store: Store) -> None:
    store.enqueue_job("calibrate", None, "paper")
    store.enqueue_job("calibrate", None, "paper")
    job = store.claim_job("mine")
    assert job is not None

    assert not store.finish_job(job.id, "someone else", JobStatus.SUCCEEDED)
    assert store.fail_running_jobs("interrupted") == [job.id]
    assert not store.finish_job(job.id, "mine", JobStatus.SUCCEEDED)  # recovered: the lease is gone
    recovered = store.job(job.id)
    assert recovered.status == JobStatus.FAILED and recovered.error == "interrupted"
    assert store.job(2).status == JobStatus.QUEUED  # queued jobs are left to run


def test_cancel_is_immediate_when_queued_a_request_when_running_and_refused_when_finished(store: Store) -> None:
    queued = store.enqueue_job("calibrate", None, "paper")
    assert store.request_cancel(queued.id).status == JobStatus.CANCELLED

    store.enqueue_job("calibrate", None, "paper")
    running = store.claim_job("lease")
    assert running is not None
    assert store.request_cancel(running.id).cancel_requested and store.cancel_requested(running.id)
    store.finish_job(running.id, "lease", JobStatus.CANCELLED, "cancelled")

    with pytest.raises(ConflictError, match="already cancelled"):
        store.request_cancel(running.id)
    with pytest.raises(NotFoundError, match="job 99"):
        store.request_cancel(99)


def test_positions_and_captures_round_trip_and_capture_numbers_count_per_height(store: Store, tmp_path: Path) -> None:
    session = store.create_session("full", "monday")
    assert session.folder == "000001"  # relative to the sessions folder, so a data folder can move
    assert store.next_capture(session.id, 1) == 1

    store.add_position(session.id, "h01-c1", 1, 1, [{"serial": "a", "ok": True}, {"serial": "b", "ok": False}])

    assert store.next_capture(session.id, 1) == 2 and store.next_capture(session.id, 2) == 1
    [position] = store.positions(session.id)
    assert position.name == "h01-c1" and [c["serial"] for c in position.cameras] == ["a", "b"]
    with pytest.raises(sqlite3.IntegrityError):
        store.add_position(session.id, "h01-c1", 1, 1, [])
    assert len(store.positions(session.id)) == 1  # the failed insert left nothing behind



def test_a_position_and_the_response_to_its_idempotency_key_are_recorded_together(store: Store) -> None:
    session = store.create_session("full", "keys")
    request = IdempotentRequest(f"capture:{session.id}", "k-1", "hash")
    store.add_position(session.id, "h01-c1", 1, 1, [{"serial": "a", "ok": True}],
                       response=(request, {"position": "h01-c1"}))
    assert store.idempotent_response(request.scope, "k-1").body == {"position": "h01-c1"}

    unwritable = {"position": "h02-c1", "elapsed_s": object()}  # the response cannot be stored...
    with pytest.raises(TypeError):
        store.add_position(session.id, "h02-c1", 2, 1, [], response=(IdempotentRequest(request.scope, "k-2", "h"),
                                                                      unwritable))
    assert [p.name for p in store.positions(session.id)] == ["h01-c1"]  # ...so neither is the position
    assert store.idempotent_response(request.scope, "k-2") is None


def test_idempotency_records_and_nightly_claims(store: Store) -> None:
    store.save_idempotent_response(IdempotentRequest("capture:1", "key", "hash"), 201, {"position": "h01-c1"})
    store.save_idempotent_response(IdempotentRequest("capture:1", "key", "other"), 201, {"position": "h01-c2"})

    saved = store.idempotent_response("capture:1", "key")  # the first one wins
    assert saved is not None and saved.body == {"position": "h01-c1"} and saved.request_hash == "hash"
    assert store.idempotent_response("capture:2", "key") is None

    assert store.claim_night("2026-12-13T03:00+01:00")
    assert not store.claim_night("2026-12-13T03:00+01:00")
    assert store.fail_running_nights("interrupted") == ["2026-12-13T03:00+01:00"]
    assert store.night("2026-12-13T03:00+01:00").status == "failed"
