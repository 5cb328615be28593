"""Backup and restore of a data folder: the database, every calibration version and every session.

A backup may be taken while the service runs: the database is copied with SQLite's online backup
(a consistent snapshot between transactions) and only files the snapshot refers to are archived,
so a version being published at that moment is either wholly in the archive or not at all.
Restoring checks the archive before it touches anything (database integrity, every version file
against its recorded SHA-256) and swaps folders by rename, so a failed restore leaves the data
folder as it was; an existing data folder is kept beside the restored one, never deleted.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import tarfile
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from cameras.capture import TEMP_SUFFIX
from service.publishing import Publisher
from service.store import ServiceError, open_store

MANIFEST = "backup.json"
DATABASE = "booth.db"
BOOTH_FILE = "booth.toml"
FORMAT = 1


class BackupError(ServiceError):
    """Raised when a backup cannot be written or an archive cannot be restored; names the file."""


@dataclass(frozen=True, slots=True)
class BackupSummary:
    """What an archive holds."""

    archive: Path
    versions: int
    current: int | None
    sessions: int
    files: int


def _snapshot(database: Path, out: Path) -> None:
    source = sqlite3.connect(f"file:{database}?mode=ro", uri=True)
    target = sqlite3.connect(out)
    try:
        source.backup(target)
    finally:
        target.close()
        source.close()


def _referenced_files(snapshot: Path, data_dir: Path) -> tuple[list[Path], int, int | None, int]:
    store = open_store(snapshot)
    try:
        versions = store.versions()
        current = store.current()
        files = [data_dir / "versions" / name for v in versions for name in (v.file, v.report_file) if name]
        sessions = [data_dir / "sessions" / s.folder for s in store.sessions()]
    finally:
        store.close()
    files += [path for folder in sessions if folder.is_dir() for path in sorted(folder.rglob("*"))
              if path.is_file() and not path.name.endswith(TEMP_SUFFIX)]  # a capture being written is not yet data
    return files, len(versions), None if current is None else current.version, len(sessions)


def create_backup(data_dir: Path, archive: Path) -> BackupSummary:
    """Write ``archive`` (.tar.gz) from ``data_dir``; safe while the service is running."""
    data_dir = Path(data_dir)
    database = data_dir / DATABASE
    if not database.is_file():
        raise BackupError(f"{database}: no database here; is {data_dir} a booth data folder?")
    if archive.exists():
        raise BackupError(f"{archive}: already exists; choose a new name")
    with tempfile.TemporaryDirectory(prefix=".backup-", dir=archive.parent) as scratch:
        snapshot = Path(scratch) / DATABASE
        _snapshot(database, snapshot)
        files, versions, current, sessions = _referenced_files(snapshot, data_dir)
        manifest = {"format": FORMAT, "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    "versions": versions, "current": current, "sessions": sessions}
        (Path(scratch) / MANIFEST).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        partial = Path(scratch) / "archive.tar.gz"
        with tarfile.open(partial, "w:gz") as tar:
            tar.add(Path(scratch) / MANIFEST, MANIFEST)
            tar.add(snapshot, DATABASE)
            if (data_dir / BOOTH_FILE).is_file():
                tar.add(data_dir / BOOTH_FILE, BOOTH_FILE)
            for path in files:
                if not path.is_file():
                    raise BackupError(f"{path}: recorded in the database but missing; the data folder is damaged")
                tar.add(path, path.relative_to(data_dir).as_posix())
        with partial.open("rb") as handle:
            os.fsync(handle.fileno())
        partial.rename(archive)
    return BackupSummary(archive, versions, current, sessions, len(files))


def _verify(folder: Path, archive: Path) -> tuple[int, int | None]:
    database = folder / DATABASE
    if not database.is_file():
        raise BackupError(f"{archive}: not a booth backup (no {DATABASE} inside)")
    connection = sqlite3.connect(database)
    try:
        verdict = connection.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        connection.close()
    if verdict != "ok":
        raise BackupError(f"{archive}: its database fails SQLite's integrity check: {verdict}")
    store = open_store(database)
    try:
        publisher = Publisher(store, folder / "versions")
        versions = store.versions()
        for record in versions:
            publisher.load(record.version)
        current = store.current()
    except ServiceError as error:
        raise BackupError(f"{archive}: {error}") from error
    finally:
        store.close()
    return len(versions), None if current is None else current.version


def _extract(archive: Path, staging: Path) -> None:
    try:
        with tarfile.open(archive, "r:gz") as tar:
            tar.extractall(staging, filter="data")  # the "data" filter refuses absolute paths, .. and devices
    except (OSError, tarfile.TarError) as error:
        raise BackupError(f"{archive}: cannot be read as a backup archive: {error}") from error


def restore_backup(archive: Path, data_dir: Path) -> tuple[BackupSummary, Path | None]:
    """Restore ``archive`` into ``data_dir`` (the service must be stopped).

    Returns the summary and where the data folder that was there before now is (None if none was).
    """
    archive, data_dir = Path(archive), Path(data_dir)
    if not archive.is_file():
        raise BackupError(f"{archive}: no such backup archive")
    data_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{data_dir.name}.restore-", dir=data_dir.parent))
    try:
        _extract(archive, staging)
        versions, current = _verify(staging, archive)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    sessions = len(list((staging / "sessions").iterdir())) if (staging / "sessions").is_dir() else 0
    files = sum(1 for path in staging.rglob("*") if path.is_file())
    kept = None
    if data_dir.exists():
        kept = data_dir.with_name(f"{data_dir.name}.before-restore-{time.strftime('%Y%m%dT%H%M%S')}")
        data_dir.rename(kept)
    staging.rename(data_dir)
    return BackupSummary(archive, versions, current, sessions, files), kept
