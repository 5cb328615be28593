"""The service's database: SQLite in WAL mode with ``synchronous=FULL`` and versioned migrations.

Tables: sessions, positions, captures (frames themselves are files in the recording-set layout),
jobs (claimed atomically), calibration versions and the one ``current`` pointer, events, tokens
(hashes only), idempotency records and nightly runs. Every public method is one short transaction;
rows come back as frozen dataclasses. Each thread gets its own connection; several processes
(the server, its job processes, ``booth recalibrate``) may share one database file.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from http import HTTPStatus
from pathlib import Path
from typing import Any

BUSY_TIMEOUT_MS = 10_000  # wait this long for another writer before giving up
EVENTS_KEPT = 20_000  # older events are pruned at start-up
SCHEMA_VERSION_PRAGMA = "user_version"


class ServiceError(Exception):
    """Base of the service layer's errors (store, publishing, auth, settings, captures, jobs)."""


class StoreError(ServiceError):
    """Raised when the database cannot be used (unknown schema version, corrupt rows)."""


class NotFoundError(StoreError):
    """Raised when a requested row (session, job, version, token) does not exist; names it."""


class ConflictError(StoreError):
    """Raised when a request conflicts with the state it acts on (e.g. cancelling a finished job)."""


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


FINISHED = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


class Role(StrEnum):
    READER = "reader"
    OPERATOR = "operator"
    ADMIN = "admin"


MIGRATIONS: tuple[str, ...] = (
    # 1: the initial schema
    """
    CREATE TABLE sessions (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        kind TEXT NOT NULL CHECK (kind IN ('full', 'nightly')),
        name TEXT NOT NULL DEFAULT '',
        folder TEXT NOT NULL DEFAULT '',
        created_at TEXT NOT NULL
    );
    CREATE TABLE positions (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        session_id INTEGER NOT NULL REFERENCES sessions(id),
        name TEXT NOT NULL,
        height INTEGER NOT NULL,
        capture INTEGER NOT NULL,
        created_at TEXT NOT NULL,
        UNIQUE (session_id, name)
    );
    CREATE TABLE captures (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        position_id INTEGER NOT NULL REFERENCES positions(id),
        serial TEXT NOT NULL,
        ok INTEGER NOT NULL,
        summary TEXT NOT NULL,
        UNIQUE (position_id, serial)
    );
    CREATE TABLE jobs (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        kind TEXT NOT NULL,
        session_id INTEGER REFERENCES sessions(id),
        method TEXT NOT NULL,
        params TEXT NOT NULL DEFAULT '{}',
        status TEXT NOT NULL,
        stage TEXT NOT NULL DEFAULT '',
        progress REAL NOT NULL DEFAULT 0,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        lease TEXT NOT NULL DEFAULT '',
        error TEXT,
        version INTEGER,
        outcome TEXT NOT NULL DEFAULT '{}',
        created_at TEXT NOT NULL,
        started_at TEXT,
        finished_at TEXT
    );
    CREATE INDEX jobs_by_status ON jobs (status, id);
    CREATE TABLE versions (
        version INTEGER PRIMARY KEY,
        created_at TEXT NOT NULL,
        method TEXT NOT NULL,
        file TEXT NOT NULL,
        sha256 TEXT NOT NULL,
        report_file TEXT NOT NULL DEFAULT '',
        job_id INTEGER REFERENCES jobs(id),
        session_id INTEGER REFERENCES sessions(id),
        origin TEXT NOT NULL,
        gate_passed INTEGER NOT NULL,
        gate_reasons TEXT NOT NULL DEFAULT '[]'
    );
    CREATE TABLE current (
        id INTEGER PRIMARY KEY CHECK (id = 1),
        version INTEGER NOT NULL REFERENCES versions(version),
        changed_at TEXT NOT NULL,
        reason TEXT NOT NULL
    );
    CREATE TABLE events (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        at TEXT NOT NULL,
        kind TEXT NOT NULL,
        data TEXT NOT NULL
    );
    CREATE TABLE tokens (
        id TEXT PRIMARY KEY,
        role TEXT NOT NULL CHECK (role IN ('reader', 'operator', 'admin')),
        hash TEXT NOT NULL,
        name TEXT NOT NULL DEFAULT '',
        created_at TEXT NOT NULL,
        revoked_at TEXT
    );
    CREATE TABLE idempotency (
        scope TEXT NOT NULL,
        key TEXT NOT NULL,
        request_hash TEXT NOT NULL,
        status INTEGER NOT NULL,
        body TEXT NOT NULL,
        created_at TEXT NOT NULL,
        PRIMARY KEY (scope, key)
    );
    CREATE TABLE nightly_runs (
        slot TEXT PRIMARY KEY,
        status TEXT NOT NULL,
        action TEXT NOT NULL DEFAULT '',
        reason TEXT NOT NULL DEFAULT '',
        details TEXT NOT NULL DEFAULT '{}',
        session_id INTEGER REFERENCES sessions(id),
        job_id INTEGER REFERENCES jobs(id),
        version INTEGER,
        started_at TEXT NOT NULL,
        finished_at TEXT
    );
    """,
)


def utc_now() -> str:
    """Now as ISO 8601 UTC with microseconds (sortable text)."""
    return datetime.now(UTC).isoformat().replace("+00:00", "Z")


@dataclass(frozen=True, slots=True)
class SessionRecord:
    id: int
    kind: str
    name: str
    folder: str
    created_at: str


@dataclass(frozen=True, slots=True)
class PositionRecord:
    id: int
    session_id: int
    name: str
    height: int
    capture: int
    created_at: str
    cameras: tuple[dict[str, Any], ...]  # the per-camera capture summaries


@dataclass(frozen=True, slots=True)
class JobRecord:
    id: int
    kind: str
    session_id: int | None
    method: str
    params: dict[str, Any]
    status: JobStatus
    stage: str
    progress: float
    cancel_requested: bool
    lease: str
    error: str | None
    version: int | None
    outcome: dict[str, Any]
    created_at: str
    started_at: str | None
    finished_at: str | None


@dataclass(frozen=True, slots=True)
class VersionRecord:
    version: int
    created_at: str
    method: str
    file: str
    sha256: str
    report_file: str
    job_id: int | None
    session_id: int | None
    origin: str
    gate_passed: bool
    gate_reasons: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class CurrentRecord:
    version: int
    changed_at: str
    reason: str


@dataclass(frozen=True, slots=True)
class EventRecord:
    id: int
    at: str
    kind: str
    data: dict[str, Any]


@dataclass(frozen=True, slots=True)
class TokenRecord:
    id: str
    role: Role
    hash: str
    name: str
    created_at: str
    revoked_at: str | None


@dataclass(frozen=True, slots=True)
class IdempotentResponse:
    request_hash: str
    status: int
    body: dict[str, Any]


@dataclass(frozen=True, slots=True)
class IdempotentRequest:
    """A request made under an Idempotency-Key: where the key applies, the key, the request's hash."""

    scope: str
    key: str
    request_hash: str


@dataclass(frozen=True, slots=True)
class NightlyRunRecord:
    slot: str
    status: str
    action: str
    reason: str
    details: dict[str, Any]
    session_id: int | None
    job_id: int | None
    version: int | None
    started_at: str
    finished_at: str | None


def _job(row: sqlite3.Row) -> JobRecord:
    return JobRecord(
        id=row["id"], kind=row["kind"], session_id=row["session_id"], method=row["method"],
        params=json.loads(row["params"]), status=JobStatus(row["status"]), stage=row["stage"],
        progress=row["progress"], cancel_requested=bool(row["cancel_requested"]), lease=row["lease"],
        error=row["error"], version=row["version"], outcome=json.loads(row["outcome"]),
        created_at=row["created_at"], started_at=row["started_at"], finished_at=row["finished_at"],
    )


def _version(row: sqlite3.Row) -> VersionRecord:
    return VersionRecord(
        version=row["version"], created_at=row["created_at"], method=row["method"], file=row["file"],
        sha256=row["sha256"], report_file=row["report_file"], job_id=row["job_id"], session_id=row["session_id"],
        origin=row["origin"], gate_passed=bool(row["gate_passed"]), gate_reasons=tuple(json.loads(row["gate_reasons"])),
    )


def _night(row: sqlite3.Row) -> NightlyRunRecord:
    return NightlyRunRecord(
        slot=row["slot"], status=row["status"], action=row["action"], reason=row["reason"],
        details=json.loads(row["details"]), session_id=row["session_id"], job_id=row["job_id"],
        version=row["version"], started_at=row["started_at"], finished_at=row["finished_at"],
    )


def _token(row: sqlite3.Row) -> TokenRecord:
    return TokenRecord(row["id"], Role(row["role"]), row["hash"], row["name"], row["created_at"], row["revoked_at"])


class Store:
    """The SQLite database at ``path`` (created and migrated by ``open_store``)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._lock = threading.Lock()

    # -- connections -------------------------------------------------------------------------

    def connection(self) -> sqlite3.Connection:
        """This thread's connection (autocommit mode; transactions are explicit)."""
        connection = getattr(self._local, "connection", None)
        if connection is None:
            connection = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None, check_same_thread=False
            )  # one connection per thread; close() may run in another
            connection.row_factory = sqlite3.Row
            connection.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            connection.execute("PRAGMA journal_mode = WAL")
            connection.execute("PRAGMA synchronous = FULL")
            connection.execute("PRAGMA foreign_keys = ON")
            self._local.connection = connection
            with self._lock:
                self._connections.append(connection)
        return connection

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed on success, rolled back on any error."""
        connection = self.connection()
        connection.execute("BEGIN IMMEDIATE")
        try:
            yield connection
        except BaseException:
            if connection.in_transaction:  # SQLite rolls back by itself after some errors (a full disk)
                connection.execute("ROLLBACK")
            raise
        connection.execute("COMMIT")

    def check_writable(self, timeout_s: float) -> None:
        """Take the write lock and give it back, writing nothing (on a fresh connection, so no
        thread's transaction is disturbed); raises sqlite3.Error when the database cannot be written
        now: a read-only file or folder, or a lock held longer than ``timeout_s``."""
        uri = f"{self.path.resolve().as_uri()}?mode=rw"  # never creates a missing database
        with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=timeout_s, isolation_level=None)) as connection:
            connection.execute("BEGIN IMMEDIATE")
            connection.execute("ROLLBACK")

    def close(self) -> None:
        """Close every connection this store opened (in any thread)."""
        with self._lock:
            for connection in self._connections:
                connection.close()
            self._connections.clear()
        self._local = threading.local()

    def _one(self, sql: str, *args: Any) -> sqlite3.Row | None:
        return self.connection().execute(sql, args).fetchone()

    def _all(self, sql: str, *args: Any) -> list[sqlite3.Row]:
        return self.connection().execute(sql, args).fetchall()

    # -- schema ------------------------------------------------------------------------------

    def schema_version(self) -> int:
        return int(self._one(f"PRAGMA {SCHEMA_VERSION_PRAGMA}")[0])

    def migrate(self) -> int:
        """Apply the migrations this database lacks, each in its own transaction; returns the version.

        The version is read inside each write transaction, so processes opening a new database at
        once (two ``booth token create`` runs, the service and a timer) apply every step exactly once.
        """
        connection = self.connection()
        while True:
            with self.transaction():
                current = self.schema_version()
                if current > len(MIGRATIONS):
                    raise StoreError(
                        f"{self.path}: schema version {current} is newer than this program knows "
                        f"({len(MIGRATIONS)}); upgrade the service"
                    )
                if current == len(MIGRATIONS):
                    return current
                for statement in (s.strip() for s in MIGRATIONS[current].split(";")):
                    if statement:
                        connection.execute(statement)
                connection.execute(f"PRAGMA {SCHEMA_VERSION_PRAGMA} = {current + 1}")

    # -- sessions, positions, captures -------------------------------------------------------

    def create_session(self, kind: str, name: str) -> SessionRecord:
        """A new session; its frames go to ``<sessions dir>/<folder>`` (relative: data folders move)."""
        with self.transaction() as connection:
            cursor = connection.execute(
                "INSERT INTO sessions (kind, name, created_at) VALUES (?, ?, ?)", (kind, name, utc_now())
            )
            session_id = int(cursor.lastrowid or 0)
            connection.execute("UPDATE sessions SET folder = ? WHERE id = ?", (f"{session_id:06d}", session_id))
        return self.session(session_id)

    def session(self, session_id: int) -> SessionRecord:
        row = self._one("SELECT * FROM sessions WHERE id = ?", session_id)
        if row is None:
            raise NotFoundError(f"session {session_id} does not exist")
        return SessionRecord(row["id"], row["kind"], row["name"], row["folder"], row["created_at"])

    def sessions(self, kind: str | None = None) -> list[SessionRecord]:
        rows = self._all("SELECT * FROM sessions WHERE ? IS NULL OR kind = ? ORDER BY id", kind, kind)
        return [SessionRecord(r["id"], r["kind"], r["name"], r["folder"], r["created_at"]) for r in rows]

    def next_capture(self, session_id: int, height: int) -> int:
        """The next capture number (from 1) at ``height`` in the session."""
        row = self._one(
            "SELECT COALESCE(MAX(capture), 0) FROM positions WHERE session_id = ? AND height = ?", session_id, height
        )
        return int(row[0]) + 1

    def add_position(self, session_id: int, name: str, height: int, capture: int,
                     cameras: list[dict[str, Any]], event: dict[str, Any] | None = None,
                     response: tuple[IdempotentRequest, dict[str, Any]] | None = None) -> PositionRecord:
        """Record a captured position and its per-camera summaries (each with ``serial`` and ``ok``),
        with ``event`` the ``capture`` event that says so and with ``response`` the answer a repeat
        of its Idempotency-Key request gets (201), all in the same transaction: a crash can never
        leave a recorded capture whose key would capture again."""
        with self.transaction() as connection:
            cursor = connection.execute(
                "INSERT INTO positions (session_id, name, height, capture, created_at) VALUES (?, ?, ?, ?, ?)",
                (session_id, name, height, capture, utc_now()),
            )
            position_id = int(cursor.lastrowid or 0)
            connection.executemany(
                "INSERT INTO captures (position_id, serial, ok, summary) VALUES (?, ?, ?, ?)",
                [(position_id, c["serial"], int(bool(c.get("ok", True))), json.dumps(c)) for c in cameras],
            )
            if event is not None:
                self.add_event("capture", event, connection)
            if response is not None:
                request, body = response
                self.save_idempotent_response(request, HTTPStatus.CREATED, body, connection)
        return self.positions(session_id, name)[0]

    def update_captures(self, session_id: int, name: str, cameras: list[dict[str, Any]],
                        event: dict[str, Any]) -> None:
        """Replace the per-camera summaries of a recorded position (a capture's cube check), with
        ``event`` the ``capture_check`` event that says so, in one transaction. Raises NotFoundError
        when the session has no such position."""
        with self.transaction() as connection:
            row = connection.execute("SELECT id FROM positions WHERE session_id = ? AND name = ?",
                                     (session_id, name)).fetchone()
            if row is None:
                raise NotFoundError(f"session {session_id} has no position {name}")
            connection.executemany("UPDATE captures SET summary = ? WHERE position_id = ? AND serial = ?",
                                   [(json.dumps(c), row["id"], c["serial"]) for c in cameras])
            self.add_event("capture_check", event, connection)

    def positions(self, session_id: int, name: str | None = None) -> list[PositionRecord]:
        rows = self._all(
            "SELECT * FROM positions WHERE session_id = ? AND (? IS NULL OR name = ?) ORDER BY name",
            session_id, name, name,
        )
        records = []
        for row in rows:
            summaries = self._all("SELECT summary FROM captures WHERE position_id = ? ORDER BY serial", row["id"])
            records.append(PositionRecord(
                row["id"], row["session_id"], row["name"], row["height"], row["capture"], row["created_at"],
                tuple(json.loads(s["summary"]) for s in summaries),
            ))
        return records

    # -- jobs --------------------------------------------------------------------------------

    def enqueue_job(self, kind: str, session_id: int | None, method: str,
                    params: dict[str, Any] | None = None) -> JobRecord:
        with self.transaction() as connection:
            cursor = connection.execute(
                "INSERT INTO jobs (kind, session_id, method, params, status, created_at) VALUES (?, ?, ?, ?, ?, ?)",
                (kind, session_id, method, json.dumps(params or {}), JobStatus.QUEUED, utc_now()),
            )
        return self.job(int(cursor.lastrowid or 0))

    def job(self, job_id: int) -> JobRecord:
        row = self._one("SELECT * FROM jobs WHERE id = ?", job_id)
        if row is None:
            raise NotFoundError(f"job {job_id} does not exist")
        return _job(row)

    def jobs(self, status: JobStatus | None = None) -> list[JobRecord]:
        rows = self._all("SELECT * FROM jobs WHERE ? IS NULL OR status = ? ORDER BY id", status, status)
        return [_job(row) for row in rows]

    def claim_job(self, lease: str) -> JobRecord | None:
        """Atomically take the oldest queued job (status -> running, ``lease`` recorded), or None."""
        row = self._one(
            "UPDATE jobs SET status = ?, lease = ?, started_at = ?, stage = 'starting' "
            "WHERE id = (SELECT id FROM jobs WHERE status = ? ORDER BY id LIMIT 1) AND status = ? RETURNING *",
            JobStatus.RUNNING, lease, utc_now(), JobStatus.QUEUED, JobStatus.QUEUED,
        )
        return None if row is None else _job(row)

    def set_job_progress(self, job_id: int, stage: str, progress: float) -> None:
        self.connection().execute(
            "UPDATE jobs SET stage = ?, progress = ? WHERE id = ? AND status = ?",
            (stage, progress, job_id, JobStatus.RUNNING),
        )

    def request_cancel(self, job_id: int) -> JobRecord:
        """Cancel a queued job now; ask a running one to stop at its next check. Finished: ConflictError."""
        with self.transaction() as connection:
            job = self.job(job_id)
            if job.status == JobStatus.QUEUED:
                connection.execute(
                    "UPDATE jobs SET status = ?, finished_at = ?, error = ? WHERE id = ?",
                    (JobStatus.CANCELLED, utc_now(), "cancelled before it started", job_id),
                )
            elif job.status == JobStatus.RUNNING:
                connection.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
            else:
                raise ConflictError(f"job {job_id} already {job.status}")
        return self.job(job_id)

    def cancel_requested(self, job_id: int) -> bool:
        row = self._one("SELECT cancel_requested FROM jobs WHERE id = ?", job_id)
        return bool(row and row[0])

    def finish_job(self, job_id: int, lease: str, status: JobStatus, error: str | None = None,
                   version: int | None = None, outcome: dict[str, Any] | None = None,
                   connection: sqlite3.Connection | None = None) -> bool:
        """Finish a running job that still holds ``lease``; False if it was taken away (e.g. recovered)."""
        cursor = (connection or self.connection()).execute(
            "UPDATE jobs SET status = ?, error = ?, version = ?, outcome = ?, finished_at = ?, "
            "progress = CASE WHEN ? = 'succeeded' THEN 1 ELSE progress END "
            "WHERE id = ? AND status = ? AND lease = ?",
            (status, error, version, json.dumps(outcome or {}), utc_now(), status, job_id, JobStatus.RUNNING, lease),
        )
        return cursor.rowcount == 1

    def fail_running_jobs(self, reason: str) -> list[int]:
        """Mark every running job failed with ``reason`` (at start-up: they were left by a crash)."""
        rows = self._all(
            "UPDATE jobs SET status = ?, error = ?, finished_at = ? WHERE status = ? RETURNING id",
            JobStatus.FAILED, reason, utc_now(), JobStatus.RUNNING,
        )
        return sorted(row["id"] for row in rows)

    def job_counts(self) -> list[tuple[str, str, int]]:
        """``(kind, status, count)`` of every job ever queued."""
        rows = self._all("SELECT kind, status, COUNT(*) AS n FROM jobs GROUP BY kind, status ORDER BY kind, status")
        return [(row["kind"], row["status"], int(row["n"])) for row in rows]

    def job_durations(self) -> list[tuple[str, str, float]]:
        """``(kind, status, seconds from start to end)`` of every job that started and ended."""
        rows = self._all(
            "SELECT kind, status, (julianday(finished_at) - julianday(started_at)) * 86400.0 AS seconds FROM jobs "
            "WHERE started_at IS NOT NULL AND finished_at IS NOT NULL ORDER BY id"
        )
        return [(row["kind"], row["status"], max(0.0, float(row["seconds"]))) for row in rows
                if row["seconds"] is not None]

    # -- calibration versions ----------------------------------------------------------------

    def next_version(self, connection: sqlite3.Connection) -> int:
        """The number the next version gets (inside the caller's write transaction)."""
        return int(connection.execute("SELECT COALESCE(MAX(version), 0) + 1 FROM versions").fetchone()[0])

    def insert_version(self, connection: sqlite3.Connection, record: VersionRecord) -> None:
        connection.execute(
            "INSERT INTO versions (version, created_at, method, file, sha256, report_file, job_id, session_id, "
            "origin, gate_passed, gate_reasons) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (record.version, record.created_at, record.method, record.file, record.sha256, record.report_file,
             record.job_id, record.session_id, record.origin, int(record.gate_passed),
             json.dumps(list(record.gate_reasons))),
        )

    def set_current(self, connection: sqlite3.Connection, version: int, reason: str) -> None:
        connection.execute(
            "INSERT INTO current (id, version, changed_at, reason) VALUES (1, ?, ?, ?) "
            "ON CONFLICT (id) DO UPDATE SET version = excluded.version, changed_at = excluded.changed_at, "
            "reason = excluded.reason",
            (version, utc_now(), reason),
        )

    def version(self, version: int) -> VersionRecord:
        row = self._one("SELECT * FROM versions WHERE version = ?", version)
        if row is None:
            raise NotFoundError(f"calibration version {version} does not exist")
        return _version(row)

    def versions(self) -> list[VersionRecord]:
        return [_version(row) for row in self._all("SELECT * FROM versions ORDER BY version")]

    def current(self) -> CurrentRecord | None:
        row = self._one("SELECT version, changed_at, reason FROM current WHERE id = 1")
        return None if row is None else CurrentRecord(row["version"], row["changed_at"], row["reason"])

    def latest_full_session(self) -> SessionRecord | None:
        """The newest full session that produced a calibration version."""
        row = self._one(
            "SELECT s.* FROM sessions s JOIN versions v ON v.session_id = s.id WHERE s.kind = 'full' "
            "ORDER BY v.version DESC LIMIT 1"
        )
        return None if row is None else SessionRecord(row["id"], row["kind"], row["name"], row["folder"],
                                                       row["created_at"])

    def session_version(self, session_id: int) -> VersionRecord | None:
        """The newest version calibrated from this session alone (its ``origin`` is ``calibrate``)."""
        row = self._one(
            "SELECT * FROM versions WHERE session_id = ? AND origin = 'calibrate' ORDER BY version DESC LIMIT 1",
            session_id,
        )
        return None if row is None else _version(row)

    # -- events ------------------------------------------------------------------------------

    def add_event(self, kind: str, data: dict[str, Any], connection: sqlite3.Connection | None = None) -> int:
        """Append an event (inside the caller's transaction when ``connection`` is given)."""
        cursor = (connection or self.connection()).execute(
            "INSERT INTO events (at, kind, data) VALUES (?, ?, ?)", (utc_now(), kind, json.dumps(data))
        )
        return int(cursor.lastrowid or 0)

    def events_after(self, after_id: int, limit: int) -> list[EventRecord]:
        rows = self._all("SELECT * FROM events WHERE id > ? ORDER BY id LIMIT ?", after_id, limit)
        return [EventRecord(r["id"], r["at"], r["kind"], json.loads(r["data"])) for r in rows]

    def last_event_id(self) -> int:
        return int(self._one("SELECT COALESCE(MAX(id), 0) FROM events")[0])

    def prune_events(self, keep: int = EVENTS_KEPT) -> None:
        self.connection().execute("DELETE FROM events WHERE id <= (SELECT MAX(id) FROM events) - ?", (keep,))

    # -- tokens ------------------------------------------------------------------------------

    def add_token(self, token_id: str, role: Role, token_hash: str, name: str = "") -> TokenRecord:
        self.connection().execute(
            "INSERT INTO tokens (id, role, hash, name, created_at) VALUES (?, ?, ?, ?, ?)",
            (token_id, role, token_hash, name, utc_now()),
        )
        return self.token(token_id)

    def token(self, token_id: str) -> TokenRecord:
        row = self._one("SELECT * FROM tokens WHERE id = ?", token_id)
        if row is None:
            raise NotFoundError(f"token {token_id} does not exist")
        return _token(row)

    def find_token(self, token_id: str) -> TokenRecord | None:
        row = self._one("SELECT * FROM tokens WHERE id = ? AND revoked_at IS NULL", token_id)
        return None if row is None else _token(row)

    def tokens(self) -> list[TokenRecord]:
        return [_token(row) for row in self._all("SELECT * FROM tokens ORDER BY created_at, id")]

    def revoke_token(self, token_id: str) -> TokenRecord:
        cursor = self.connection().execute(
            "UPDATE tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL", (utc_now(), token_id)
        )
        if cursor.rowcount == 0:
            self.token(token_id)  # NotFoundError when it never existed
        return self.token(token_id)

    def active_token_count(self) -> int:
        return int(self._one("SELECT COUNT(*) FROM tokens WHERE revoked_at IS NULL")[0])

    # -- idempotency -------------------------------------------------------------------------

    def idempotent_response(self, scope: str, key: str) -> IdempotentResponse | None:
        row = self._one("SELECT * FROM idempotency WHERE scope = ? AND key = ?", scope, key)
        return None if row is None else IdempotentResponse(row["request_hash"], row["status"], json.loads(row["body"]))

    def save_idempotent_response(self, request: IdempotentRequest, status: int, body: dict[str, Any],
                                 connection: sqlite3.Connection | None = None) -> None:
        (connection or self.connection()).execute(
            "INSERT OR IGNORE INTO idempotency (scope, key, request_hash, status, body, created_at) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (request.scope, request.key, request.request_hash, status, json.dumps(body), utc_now()),
        )

    # -- nightly runs ------------------------------------------------------------------------

    def claim_night(self, slot: str) -> bool:
        """Atomically claim the nightly run of ``slot``; False if any process already did."""
        cursor = self.connection().execute(
            "INSERT OR IGNORE INTO nightly_runs (slot, status, started_at) VALUES (?, 'running', ?)",
            (slot, utc_now()),
        )
        return cursor.rowcount == 1

    def update_night(self, slot: str, **fields: Any) -> NightlyRunRecord:
        allowed = {"status", "action", "reason", "details", "session_id", "job_id", "version", "finished_at"}
        unknown = set(fields) - allowed
        if unknown:
            raise StoreError(f"nightly run: unknown fields {sorted(unknown)}")
        values = {k: json.dumps(v) if k == "details" else v for k, v in fields.items()}
        assignments = ", ".join(f"{name} = ?" for name in values)
        self.connection().execute(f"UPDATE nightly_runs SET {assignments} WHERE slot = ?", (*values.values(), slot))
        return self.night(slot)

    def night(self, slot: str) -> NightlyRunRecord:
        row = self._one("SELECT * FROM nightly_runs WHERE slot = ?", slot)
        if row is None:
            raise NotFoundError(f"nightly run {slot} does not exist")
        return _night(row)

    def nights(self) -> list[NightlyRunRecord]:
        return [_night(row) for row in self._all("SELECT * FROM nightly_runs ORDER BY slot")]

    def fail_running_nights(self, reason: str) -> list[str]:
        """Mark nightly runs failed that a crash interrupted (their job, if any, is not queued or running)."""
        rows = self._all(
            "UPDATE nightly_runs SET status = 'failed', reason = ?, finished_at = ? WHERE status = 'running' "
            "AND (job_id IS NULL OR job_id IN (SELECT id FROM jobs WHERE status NOT IN (?, ?))) RETURNING slot",
            reason, utc_now(), JobStatus.QUEUED, JobStatus.RUNNING,
        )
        return sorted(row["slot"] for row in rows)


def open_store(path: Path) -> Store:
    """Open (creating and migrating if needed) the database at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    store = Store(path)
    store.migrate()
    return store
