"""Exclusive locks that name their holder: one server per data dir and per bus, one writer
per recording.

Two kinds, both taken by the kernel and released by it when their process dies (SIGKILL
and power loss included; nothing stale is ever left to clean up):

- :class:`ExclusiveLock` - ``flock(LOCK_EX | LOCK_NB)`` on a lock file, held for as long
  as the object lives (the server's life). The holder writes its pid and what it is into
  the file, so a second comer is refused with a sentence naming it (:class:`LockHeld`).
  The file is never deleted: deleting a lock file lets a third process lock a new file
  of the same name while the second still holds the old one.
- :func:`lock_for_writing` / :func:`writer_pid` - a POSIX record lock (``lockf``) on a
  file being written (a recording's ``.part``); ``F_GETLK`` tells another process the
  writer's pid, so nothing recovers a recording that is still being written.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import struct
from pathlib import Path

#: ``struct flock`` on Linux: l_type, l_whence (short), l_start, l_len (off_t), l_pid.
_FLOCK = "hhqqi"


class LockHeld(RuntimeError):
    """The lock is held by another process: ``pid`` (None if it could not be read) and
    ``holder`` (what it wrote of itself)."""

    def __init__(self, path: Path, pid: int | None, holder: str) -> None:
        self.path, self.pid, self.holder = path, pid, holder
        who = f"pid {pid}" if pid is not None else "a process whose pid could not be read"
        super().__init__(f"{path} is held by {holder or 'another process'} ({who})")


def _read_holder(path: Path) -> tuple[int | None, str]:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return None, ""
    first, _, rest = text.partition(" ")
    return (int(first), rest) if first.isdigit() else (None, text)


class ExclusiveLock:
    """``flock`` on ``path`` (created 0600), or :class:`LockHeld` naming the holder.

    ``what`` (e.g. ``"hipexo serve (API port 8000)"``) is written with the pid for the
    next comer to read. :meth:`release` (or the process's end) lets go."""

    def __init__(self, path: Path, what: str) -> None:
        self.path = path
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            pid, holder = _read_holder(path)
            raise LockHeld(path, pid, holder) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {what}\n".encode(), 0)
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> ExclusiveLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_for_writing(fd: int) -> bool:
    """Mark the open file ``fd`` as being written by this process (a POSIX write lock on
    the whole file); False where the file system does not lock (nothing else changes)."""
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def writer_pid(path: Path) -> int | None:
    """The pid of another process that holds ``path`` open for writing under
    :func:`lock_for_writing`; None if none does (or the file cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        query = struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0)
        answer = fcntl.fcntl(fd, fcntl.F_GETLK, query)
    except OSError:
        return None
    finally:
        os.close(fd)
    l_type, _whence, _start, _len, pid = struct.unpack(_FLOCK, answer)
    return int(pid) if l_type != fcntl.F_UNLCK and pid > 0 else None
