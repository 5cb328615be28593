"""Backup and restore: an archive taken from a data folder restores to the same versions and sessions,
and a damaged archive is refused before anything is touched."""

from __future__ import annotations

import gzip
import io
import tarfile
from pathlib import Path

import numpy as np
import pytest

from service.backup import BackupError, create_backup, restore_backup
from service.cli import main
from service.publishing import GateVerdict, Publisher
from service.store import open_store
from tests.service.test_publishing import make_document

PASSED = GateVerdict(True, ())
CAPTURE_BYTES = b"recorded frames" * 100


def make_data_folder(data: Path, rng: np.random.Generator) -> None:
    store = open_store(data / "booth.db")
    try:
        publisher = Publisher(store, data / "versions")
        for number in (1, 2):
            publisher.publish(make_document(rng), origin="calibrate", verdict=PASSED, make_current=number == 1,
                              reason=f"version {number}", report={"n": number})
        session = store.create_session("full", "monday")
        position = data / "sessions" / session.folder / "h01-c1"
        position.mkdir(parents=True)
        (position / "213622070101.bag").write_bytes(CAPTURE_BYTES)
        (position / ".213622070102.bag.tmp").write_bytes(b"half")  # a capture being written right now
    finally:
        store.close()
    (data / "booth.toml").write_text('[cube]\nedge_m = 0.25\n', encoding="utf-8")


def test_a_backup_restores_every_version_and_session_and_keeps_the_old_folder(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    data = tmp_path / "data"
    make_data_folder(data, rng)
    archive = tmp_path / "backup.tar.gz"

    summary = create_backup(data, archive)
    assert (summary.versions, summary.current, summary.sessions) == (2, 1, 1)

    restored, kept = restore_backup(archive, data)
    assert kept is not None and (kept / "booth.db").is_file()  # never deleted
    store = open_store(data / "booth.db")
    try:
        publisher = Publisher(store, data / "versions")
        assert [v.version for v in store.versions()] == [1, 2]
        current = publisher.current()
        assert current is not None and current.record.version == 1
        assert publisher.report(2)["n"] == 2
        folder = data / "sessions" / store.sessions()[0].folder / "h01-c1"
    finally:
        store.close()
    assert (folder / "213622070101.bag").read_bytes() == CAPTURE_BYTES
    assert not (folder / ".213622070102.bag.tmp").exists()
    assert (data / "booth.toml").is_file() and restored.versions == 2


def _tampered(archive: Path, out: Path, member: str) -> None:
    """A copy of ``archive`` with one byte of ``member`` changed."""
    with tarfile.open(archive, "r:gz") as source, tarfile.open(out, "w:gz") as target:
        for info in source.getmembers():
            data = source.extractfile(info).read() if info.isfile() else b""
            if info.name == member:
                data = data[:-2] + bytes([data[-2] ^ 1]) + data[-1:]
            target.addfile(info, io.BytesIO(data))


def test_an_archive_whose_version_file_was_changed_is_refused_and_nothing_is_touched(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    data = tmp_path / "data"
    make_data_folder(data, rng)
    archive = tmp_path / "backup.tar.gz"
    create_backup(data, archive)
    bad = tmp_path / "bad.tar.gz"
    _tampered(archive, bad, "versions/extrinsics-v000001.json")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))

    with pytest.raises(BackupError, match="does not match its recorded SHA-256"):
        restore_backup(bad, data)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_garbage_and_path_escaping_archives_are_refused_naming_the_file(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.tar.gz"
    garbage.write_bytes(gzip.compress(b"not a tar archive at all" * 40))
    with pytest.raises(BackupError, match=r"garbage\.tar\.gz: cannot be read"):
        restore_backup(garbage, tmp_path / "data")

    escaping = tmp_path / "escaping.tar.gz"
    with tarfile.open(escaping, "w:gz") as tar:
        info = tarfile.TarInfo("../outside.txt")
        info.size = 3
        tar.addfile(info, io.BytesIO(b"bad"))
    with pytest.raises(BackupError, match=r"escaping\.tar\.gz"):
        restore_backup(escaping, tmp_path / "data")
    assert not (tmp_path / "outside.txt").exists() and not (tmp_path / "data").exists()


def test_the_commands_back_up_and_restore(tmp_path: Path, rng: np.random.Generator,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    make_data_folder(data, rng)
    archive = tmp_path / "nightly.tar.gz"

    assert main(["backup", str(archive), "--data", str(data)]) == 0
    assert "2 versions (current: 1), 1 sessions" in capsys.readouterr().out
    assert main(["backup", str(archive), "--data", str(data)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["restore", str(archive), "--data", str(tmp_path / "fresh")]) == 0
    assert "restored" in capsys.readouterr().out and (tmp_path / "fresh" / "booth.db").is_file()
