"""``hipexo restore`` of malformed archives: each answered with a sentence, nothing left in
the data dir, and the database verified (quick_check, a known schema) before a restore
says it is done."""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import sys
import tarfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.db.backup import DB_NAME, MANIFEST, BackupError, backup, restore
from app.db.migrate import upgrade
from controller.core.config import REPO_ROOT

Member = tuple[str, bytes]


@pytest.fixture(scope="module")
def good_db(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A real, migrated hipexo database, as a backup holds it."""
    data = tmp_path_factory.mktemp("src")
    upgrade(f"sqlite:///{data / DB_NAME}")
    out = data / "b.tar"
    backup(data_dir=data, database_url=f"sqlite:///{data / DB_NAME}", out=out)
    with tarfile.open(out) as tar:
        fh = tar.extractfile(DB_NAME)
        assert fh is not None
        return fh.read()


def _entry(name: str, data: bytes) -> dict[str, Any]:
    return {"path": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _archive(
    path: Path, members: list[Member], manifest_files: list[dict[str, Any]] | None = None
) -> Path:
    files = manifest_files if manifest_files is not None else [_entry(n, d) for n, d in members]
    manifest = {"format": "hipexo-backup", "version": 1, "database": DB_NAME, "files": files}
    with tarfile.open(path, "w") as tar:
        for name, data in [(MANIFEST, json.dumps(manifest).encode()), *members]:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def _restore(archive: Path, data_dir: Path) -> None:
    restore(archive=archive, data_dir=data_dir, database_url=f"sqlite:///{data_dir / DB_NAME}")


Case = Callable[[Path, bytes], tuple[Path, Path, str]]


def _duplicate(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    rec = ("recordings/a.mcap", b"x")
    a = _archive(tmp / "a.tar", [(DB_NAME, db), rec, rec], [_entry(DB_NAME, db), _entry(*rec)])
    return a, tmp / "d", "holds recordings/a.mcap twice"


def _file_and_folder(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    members = [(DB_NAME, db), ("recordings/a", b"x"), ("recordings/a/b.mcap", b"y")]
    return _archive(tmp / "a.tar", members), tmp / "d", "a file and a folder of one name"


def _no_sha256(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    entries = [{"path": DB_NAME, "size": len(db)}]
    return _archive(tmp / "a.tar", [(DB_NAME, db)], entries), tmp / "d", "no sha256 checksum"


def _data_dir_is_a_file(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    target = tmp / "d"
    target.write_text("not a folder")
    return _archive(tmp / "a.tar", [(DB_NAME, db)]), target, "is a file, not a folder"


def _no_database(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    return _archive(tmp / "a.tar", [("recordings/a.mcap", b"x")]), tmp / "d", "holds no database"


def _garbage_database(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    junk = b"garbage, not SQLite " * 100
    return _archive(tmp / "a.tar", [(DB_NAME, junk)]), tmp / "d", "its database is damaged"


def _empty_database(tmp: Path, db: bytes) -> tuple[Path, Path, str]:
    return _archive(tmp / "a.tar", [(DB_NAME, b"")]), tmp / "d", "holds no hipexo schema"


@pytest.mark.parametrize(
    "case",
    [
        _duplicate,
        _file_and_folder,
        _no_sha256,
        _data_dir_is_a_file,
        _no_database,
        _garbage_database,
        _empty_database,
    ],
)
def test_a_malformed_archive_is_answered_with_a_sentence_and_nothing_restored(
    tmp_path: Path, good_db: bytes, case: Case
) -> None:
    archive, data_dir, says = case(tmp_path, good_db)
    with pytest.raises(BackupError, match=says):
        _restore(archive, data_dir)
    if data_dir.is_dir():
        assert list(data_dir.iterdir()) == [], "a refused restore left files behind"


def test_the_cli_answers_a_garbage_database_with_a_sentence_not_a_traceback(
    tmp_path: Path,
) -> None:
    archive, data_dir, says = _garbage_database(tmp_path, b"")
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "restore", str(archive), "--data-dir", str(data_dir)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and "Traceback" not in done.stderr
    assert "restored" not in done.stdout


def test_a_well_formed_archive_still_restores(tmp_path: Path, good_db: bytes) -> None:
    members = [(DB_NAME, good_db), ("recordings/s/trial-1.mcap", b"mcap")]
    _restore(_archive(tmp_path / "a.tar", members), tmp_path / "d")
    assert (tmp_path / "d" / DB_NAME).read_bytes() == good_db
    assert (tmp_path / "d" / "recordings" / "s" / "trial-1.mcap").read_bytes() == b"mcap"
