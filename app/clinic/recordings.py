"""The one recording store of the clinic: file names, finishing, recovery, safe lookup.

Every trial's MCAP recording lives in ``<data dir>/recordings/trial-NNNNNN.mcap``; while
the recorder writes it, it is ``trial-NNNNNN.mcap.part`` (:func:`controller.recording.recorder.
part_path`). The supervisor asks :meth:`RecordingStore.path_for` where to record,
:meth:`RecordingStore.finish` once the trial ended (recovering a ``.part`` a dead
recorder left), and the database keeps the path *relative to the store*, so a data dir
can move. Files are owner-only (0600): they are clinical data.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from app.db import crud
from app.settings import FILE_MODE
from controller.core.config import StorageConfig
from controller.recording.recorder import RESERVE_NAME, make_reserve, part_path, recover

MB = 1024 * 1024


class InsufficientStorage(RuntimeError):
    """Too little free space for a trial (HTTP 507); the message names folder and space."""


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecordingFile:
    """A finished recording, as the database stores it."""

    path: Path
    #: Path relative to the store's root (what ``recordings.path`` holds).
    relative: str
    size_bytes: int
    sha256: str
    #: What recovery did, if the recording had to be recovered; else None.
    recovered: str | None = None


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class RecordingStore:
    """The recordings folder of one data dir."""

    def __init__(self, root: Path) -> None:
        self.root = root.resolve()

    def path_for(self, trial_id: int) -> Path:
        """Where the trial's recording is written (finished name, without ``.part``)."""
        if isinstance(trial_id, bool) or not isinstance(trial_id, int) or trial_id < 1:
            raise crud.InvalidInput(
                f"must be a positive integer, got {trial_id!r}", field="trial_id"
            )
        return self.root / f"trial-{trial_id:06d}.mcap"

    def finish(self, trial_id: int) -> RecordingFile | None:
        """The trial's finished recording, recovering a ``.part`` left by a dead writer.

        None when the trial recorded nothing. The file is made owner-only.
        """
        out = self.path_for(trial_id)
        part = part_path(out)
        note: str | None = None
        if not out.exists() and part.exists():
            report = recover(part)
            part.unlink(missing_ok=True)
            note = f"recording recovered ({report.describe()})"
            log.warning("trial %d: %s", trial_id, note)
        if not out.exists():
            return None
        out.chmod(FILE_MODE)
        return RecordingFile(
            path=out,
            relative=out.relative_to(self.root).as_posix(),
            size_bytes=out.stat().st_size,
            sha256=sha256_of(out),
            recovered=note,
        )

    def free_bytes(self) -> int:
        st = os.statvfs(self.root)
        return st.f_bavail * st.f_frsize

    def needed_bytes(self, storage: StorageConfig, max_trial_s: float) -> int:
        """What a trial may write: the floor plus its longest recording, plus the reserve
        when a full disk has used it up (it is made again before the trial starts)."""
        needed = storage.min_free_mb * MB + storage.recording_kb_per_s * 1024 * max_trial_s
        reserve = self.root / RESERVE_NAME
        held = reserve.stat().st_size if reserve.exists() else 0
        return int(needed + max(0.0, storage.reserve_mb * MB - held))

    def check_space(self, storage: StorageConfig, max_trial_s: float) -> None:
        """Refuse a trial (:class:`InsufficientStorage`) that the folder has no room for;
        re-make the reserve a full disk used up."""
        needed = self.needed_bytes(storage, max_trial_s)
        free = self.free_bytes()
        if free < needed:
            raise InsufficientStorage(
                f"not enough free space for a trial in {self.root}: {free / MB:.1f} MB free, "
                f"{needed / MB:.1f} MB needed ([storage] min_free_mb = {storage.min_free_mb:g} "
                f"plus {max_trial_s:g} s of recording at {storage.recording_kb_per_s:g} kB/s "
                "and the reserve); "
                "free space on that disk or move the data dir to a larger one"
            )
        self.keep_reserve(storage)

    def keep_reserve(self, storage: StorageConfig) -> None:
        if not make_reserve(self.root, int(storage.reserve_mb * MB)):
            log.warning("no room for the %.0f MB reserve in %s", storage.reserve_mb, self.root)

    def resolve(self, relative: str, what: str = "recording") -> Path:
        """The file of a stored relative path; NotFound if missing or outside the store."""
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root) or not path.is_file():
            raise crud.NotFound(
                f"the {what} file is missing from the recordings folder", field="recording"
            )
        return path
