"""``hipexo backup`` and ``hipexo restore``: the database and the recordings, one archive.

A backup is a tar archive (the recordings are zstd-compressed MCAP already) holding

- ``hipexo.db``: the SQLite database, copied with SQLite's online backup API, so it is a
  consistent copy while ``hipexo serve`` runs and writes;
- ``recordings/...``: every file of the recordings folder (recordings, interrupted
  ``.part`` files, outcome sidecars; not the space reserve), sub-folders included;
- ``manifest.json``: the format version, when it was made, and each file's size and
  sha256.

It is written under a temporary name, fsynced and renamed, owner-only (0600): an archive
that exists is complete. ``restore`` verifies every checksum before anything lands in the
data dir, and refuses a data dir that is not empty, so it never overwrites data.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import sqlite3
import tarfile
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any

from app.clinic.recordings import sha256_of
from app.db.health import quick_check, sqlite_path
from app.instance import LOCK_FILE
from app.settings import DIR_MODE, FILE_MODE
from controller.recording.recorder import RESERVE_NAME

MANIFEST = "manifest.json"
FORMAT = "hipexo-backup"
VERSION = 1
DB_NAME = "hipexo.db"


class BackupError(RuntimeError):
    """A backup or restore that cannot be done; the message is a sentence for the operator."""


@dataclass(frozen=True)
class BackupReport:
    path: Path
    files: int
    bytes: int


def _db_file(database_url: str) -> Path:
    path = sqlite_path(database_url)
    if path is None:
        raise BackupError(
            "hipexo backup copies a SQLite database; this server uses another one: back it "
            "up with its own tools (pg_dump) - the recordings folder is part of that backup too"
        )
    return path


def backup(*, data_dir: Path, database_url: str, out: Path) -> BackupReport:
    """Write the archive ``out`` of the data dir's database and recordings."""
    db_path = _db_file(database_url)
    if not db_path.is_file() or db_path.stat().st_size == 0:
        raise BackupError(f"there is no database to back up at {db_path}")
    recordings = data_dir / "recordings"
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".hipexo-backup-", dir=out.parent) as tmp:
        copy = Path(tmp) / DB_NAME
        src = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=30.0)
        dst = sqlite3.connect(copy)
        try:
            src.backup(dst)  # the online backup API: consistent while others write
        except sqlite3.DatabaseError as exc:
            raise BackupError(f"the database {db_path} could not be copied: {exc}") from None
        finally:
            dst.close()
            src.close()
        problem = quick_check(copy)
        if problem is not None:
            raise BackupError(f"the database {db_path} is damaged ({problem}); not backed up")
        members: list[tuple[str, Path]] = [(DB_NAME, copy)]
        if recordings.is_dir():
            for path in sorted(recordings.rglob("*")):
                if path.is_file() and path.name != RESERVE_NAME and not path.is_symlink():
                    members.append((path.relative_to(data_dir).as_posix(), path))
        entries: list[dict[str, Any]] = [
            {"path": n, "size": p.stat().st_size, "sha256": sha256_of(p)} for n, p in members
        ]
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created_at": datetime.now(UTC).isoformat(),
            "database": DB_NAME,
            "files": entries,
        }
        part = out.with_name(out.name + ".part")
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
        try:
            with os.fdopen(fd, "wb") as fh:
                with tarfile.open(fileobj=fh, mode="w") as tar:
                    data = json.dumps(manifest, indent=2).encode()
                    info = tarfile.TarInfo(MANIFEST)
                    info.size, info.mode = len(data), FILE_MODE
                    info.mtime = int(datetime.now(UTC).timestamp())
                    tar.addfile(info, io.BytesIO(data))
                    for (name, path), entry in zip(members, entries, strict=True):
                        info = tarfile.TarInfo(name)
                        info.size, info.mode = int(entry["size"]), FILE_MODE
                        info.mtime = int(path.stat().st_mtime)
                        with path.open("rb") as member:
                            tar.addfile(info, member)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(part, out)
        except BaseException:
            part.unlink(missing_ok=True)
            raise
    total = sum(int(e["size"]) for e in entries)
    return BackupReport(path=out, files=len(entries), bytes=total)


def _safe_name(name: str) -> str:
    p = PurePosixPath(name)
    if p.is_absolute() or ".." in p.parts or not p.parts:
        raise BackupError(f"the archive holds an unsafe path {name!r}; not restored")
    if p.parts[0] not in (DB_NAME, "recordings"):
        raise BackupError(f"the archive holds an unexpected file {name!r}; not restored")
    return p.as_posix()


def read_manifest(tar: tarfile.TarFile, archive: Path) -> dict[str, Any]:
    try:
        member = tar.getmember(MANIFEST)
        fh = tar.extractfile(member)
        assert fh is not None
        manifest: dict[str, Any] = json.loads(fh.read())
    except (KeyError, AssertionError, ValueError) as exc:
        raise BackupError(
            f"{archive} is not a hipexo backup (no readable manifest: {exc})"
        ) from None
    if not isinstance(manifest, dict):
        raise BackupError(f"{archive} is not a hipexo backup (its manifest is not an object)")
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise BackupError(
            f"{archive} is not a hipexo backup of version {VERSION} "
            f"(format {manifest.get('format')!r}, version {manifest.get('version')!r})"
        )
    return manifest


def _expected_files(manifest: dict[str, Any], archive: Path) -> dict[str, dict[str, Any]]:
    """The manifest's files by their safe name, each with a size and a sha256, the
    database among them, none twice; else a sentence naming what is wrong."""
    files = manifest.get("files")
    if not isinstance(files, list):
        raise BackupError(f"{archive}: its manifest lists no files; not restored")
    out: dict[str, dict[str, Any]] = {}
    for entry in files:
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise BackupError(f"{archive}: its manifest has an entry without a path; not restored")
        name = _safe_name(entry["path"])
        digest, size = entry.get("sha256"), entry.get("size")
        if not (isinstance(digest, str) and len(digest) == 64):
            raise BackupError(
                f"{archive}: its manifest gives {name} no sha256 checksum; not restored"
            )
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise BackupError(f"{archive}: its manifest gives {name} no size; not restored")
        if name in out:
            raise BackupError(f"{archive}: its manifest lists {name} twice; not restored")
        out[name] = entry
    if DB_NAME not in out:
        raise BackupError(f"{archive} holds no database ({DB_NAME}); not restored")
    return out


def _empty_data_dir(data_dir: Path) -> None:
    """``data_dir`` made (or found) empty and owner-only; a sentence if it is not."""
    if data_dir.exists() and not data_dir.is_dir():
        raise BackupError(
            f"{data_dir} is a file, not a folder: restore into an empty or new data dir"
        )
    if data_dir.exists():
        present = [p.name for p in data_dir.iterdir() if p.name != LOCK_FILE]  # ours
        if present:
            raise BackupError(
                f"{data_dir} is not empty ({', '.join(sorted(present)[:5])}); restore only "
                "into an empty or new data dir, so nothing there is overwritten"
            )
    else:
        try:
            data_dir.mkdir(parents=True, mode=DIR_MODE)
        except OSError as exc:
            raise BackupError(
                f"the data dir {data_dir} cannot be made ({exc.strerror or exc}): restore "
                "into an empty or new folder"
            ) from None
    data_dir.chmod(DIR_MODE)


def _extract(
    tar: tarfile.TarFile, archive: Path, staging: Path, expected: dict[str, dict[str, Any]]
) -> None:
    """Every member into ``staging``, each checked against its manifest entry: a member
    twice, one not in the manifest, a file where a folder is (or the other way round)
    and a checksum that does not match are refused with a sentence."""
    seen: set[str] = set()
    for member in tar:
        if member.name == MANIFEST:
            continue
        name = _safe_name(member.name)
        if name not in expected or not member.isfile():
            raise BackupError(f"{archive}: {name} is not in its manifest; not restored")
        if name in seen:
            raise BackupError(f"{archive} holds {name} twice; nothing was restored")
        dest = staging / name
        src = tar.extractfile(member)
        assert src is not None
        h = hashlib.sha256()
        try:
            dest.parent.mkdir(parents=True, exist_ok=True, mode=DIR_MODE)
            fd = os.open(dest, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
            with os.fdopen(fd, "wb") as out:
                while block := src.read(1 << 20):
                    h.update(block)
                    out.write(block)
                out.flush()
                os.fsync(out.fileno())
        except (FileExistsError, NotADirectoryError, IsADirectoryError):
            raise BackupError(
                f"{archive} holds a file and a folder of one name ({name}); nothing was restored"
            ) from None
        if h.hexdigest() != expected[name]["sha256"]:
            raise BackupError(
                f"{archive}: {name} does not match its checksum (the archive is "
                "damaged); nothing was restored"
            )
        seen.add(name)
    missing = sorted(set(expected) - seen)
    if missing:
        raise BackupError(f"{archive} lacks {', '.join(missing[:3])}; nothing was restored")


def _check_database(path: Path, archive: Path) -> str:
    """The restored database's schema revision once it passes ``PRAGMA quick_check`` and
    holds a schema these migrations know (the server upgrades an older one at start);
    else a sentence. Before this check, a garbage database was "restored" and only
    ``serve`` refused it."""
    from app.db import migrate

    problem = quick_check(path)
    if problem is not None:
        raise BackupError(f"{archive}: its database is damaged ({problem}); nothing was restored")
    try:
        revision = migrate.current(f"sqlite:///{path}")
    except Exception as exc:  # sqlalchemy's errors for a file that is no database
        raise BackupError(
            f"{archive}: its database cannot be read ({exc}); nothing was restored"
        ) from None
    if revision is None or not migrate.known(revision):
        raise BackupError(
            f"{archive}: its database holds no hipexo schema this version knows "
            f"(revision {revision!r}, newest known {migrate.head()!r}); nothing was restored"
        )
    return revision


def restore(*, archive: Path, data_dir: Path, database_url: str) -> BackupReport:
    """Restore ``archive`` into an empty (or new) ``data_dir``, every checksum verified
    and the database checked (``quick_check``, a known schema) before anything lands."""
    if not archive.is_file():
        raise BackupError(f"backup archive not found: {archive}")
    target_db = _db_file(database_url)
    if target_db.resolve() != (data_dir / DB_NAME).resolve():
        raise BackupError(
            f"restore puts the database at {data_dir / DB_NAME}, but the configured database "
            f"is {target_db}: unset HIPEXO_DATABASE_URL or point it there"
        )
    _empty_data_dir(data_dir)
    staging = data_dir / ".restoring"
    try:
        with tarfile.open(archive, mode="r:") as tar:
            expected = _expected_files(read_manifest(tar, archive), archive)
            _extract(tar, archive, staging, expected)
        _check_database(staging / DB_NAME, archive)
    except tarfile.TarError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise BackupError(f"{archive} is not a readable backup archive ({exc})") from None
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for entry in sorted(staging.iterdir()):
        entry.rename(data_dir / entry.name)
    staging.rmdir()
    (data_dir / "recordings").mkdir(exist_ok=True, mode=DIR_MODE)
    total = sum(int(e["size"]) for e in expected.values())
    return BackupReport(path=data_dir, files=len(expected), bytes=total)
