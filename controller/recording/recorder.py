"""Trial recordings: one MCAP file per trial, written off the control loop's thread.

Where it sits in the data flow (docs/architecture.md, "Data flow"): the 100 Hz
controller, the adaptation results it receives and, in simulation, the simulator's
ground truth all pass their telemetry to a :class:`Recorder`. The recorder writes one
MCAP file per trial with JSON-schema channels (one channel per topic in :data:`TOPICS`),
Unix-epoch nanosecond log times and a ``"hipexo"`` metadata record (subject, session,
trial, config, software version). The file opens in Foxglove as is, reads back with the
``mcap`` package (:func:`read_recording`, :func:`read_metadata`), and is what evaluation
reads to compare the phase estimate against ``/sim/truth``.

Never blocking the loop: :meth:`Recorder.record` only takes a timestamp and does a
``put_nowait`` into a bounded queue. When the queue is full the message is dropped and
counted, never waited for. A background thread serialises, writes and flushes.

Crash safety (issue 8): the file is written under a temporary name, ``<name>.part``
(``t.mcap`` -> ``t.mcap.part``), and renamed to its final name only once its summary and
footer are written, so a file under a final name is always a finished MCAP, and a
``.part`` file is always an interrupted recording. The writer closes the current chunk
every ``flush_interval_s`` (0.5 s by default) and fsyncs it, so a killed process or a
power cut loses at most that much plus whatever was still queued. :func:`recover` turns
an interrupted (truncated) recording into a finished one holding every message that can
still be decoded, and says how much was lost.

JSON has no NaN or infinity: non-finite floats are written as ``null``, and every number
field of the schemas accepts ``null``. A reader sees ``None`` where the loop had NaN/inf.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import os
import queue
import shutil
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any, BinaryIO, Final, Literal

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from controller.core.locks import lock_for_writing, writer_pid
from controller.recording import topics

__all__ = [
    "METADATA_KEYS",
    "METADATA_NAME",
    "TOPICS",
    "Recorder",
    "RecordingError",
    "RecordingInUse",
    "RecordingStats",
    "RecoveryReport",
    "TopicSpec",
    "part_path",
    "read_metadata",
    "read_recording",
    "make_reserve",
    "recover",
    "release_reserve",
    "trial_metadata",
]

#: Name of the MCAP metadata record that describes the trial.
METADATA_NAME: Final = "hipexo"
#: Keys the ``"hipexo"`` metadata record must hold (more are allowed).
METADATA_KEYS: Final = ("subject_code", "session_id", "trial_id", "config", "software_version")
#: Name of the metadata record :func:`recover` adds to a file it rebuilt.
RECOVERY_METADATA_NAME: Final = "hipexo.recovery"

_MAGIC: Final = b"\x89MCAP0\r\n"
_PART_SUFFIX: Final = ".part"
_PROFILE: Final = ""  # no MCAP well-known profile applies to JSON channels
_LIBRARY: Final = "hipexo.controller.recording"

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION: Final[Mapping[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class RecordingInUse(RuntimeError):
    """A ``.part`` file that a running recorder (another process) still writes."""


class RecordingError(RuntimeError):
    """The recording could not be written (disk full, I/O error); the ``.part`` file stays."""


#: The file in a recordings folder that holds space back for a full disk (see
#: :func:`make_reserve`); never a recording, never backed up.
RESERVE_NAME: Final = ".hipexo-reserve"


def make_reserve(directory: Path, size_bytes: int) -> bool:
    """Hold ``size_bytes`` of ``directory``'s file system back in :data:`RESERVE_NAME`.

    Released (:func:`release_reserve`) the moment a write fails, so what must still be
    written - a recording's end, a trial's outcome - finds room. False if there was no
    room for it (the file is then removed again).
    """
    path = directory / RESERVE_NAME
    if size_bytes <= 0:
        path.unlink(missing_ok=True)
        return True
    if path.exists() and path.stat().st_size >= size_bytes:
        return True
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            os.posix_fallocate(fd, 0, size_bytes)
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        path.unlink(missing_ok=True)
        return False
    return True


def release_reserve(directory: Path) -> bool:
    """Free the space :func:`make_reserve` held in ``directory``; True if there was some."""
    path = directory / RESERVE_NAME
    try:
        path.unlink()
    except OSError:
        return False
    return True


# --------------------------------------------------------------------------- channels


@dataclass(frozen=True)
class TopicSpec:
    """One channel of a recording: its message type, JSON schema and required keys."""

    message: type[topics.Message]

    @property
    def schema_name(self) -> str:
        return topics.schema_name(self.message)

    @property
    def schema(self) -> Mapping[str, Any]:
        return MappingProxyType(topics.json_schema(self.message))

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(self.schema.get("required", ()))


#: Every topic a recording may hold, with its message type (:mod:`controller.recording.topics`,
#: where each is declared once): the one table of channels.
TOPICS: Final[Mapping[str, TopicSpec]] = MappingProxyType(
    {m.TOPIC: TopicSpec(m) for m in topics.MESSAGES}
)


# --------------------------------------------------------------------------- metadata


def installed_version() -> str:
    """The installed hipexo version, or ``"unknown"`` (a source tree not installed)."""
    try:
        return importlib_metadata.version("hipexo")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def trial_metadata(
    *,
    subject_code: str,
    session_id: str | int,
    trial_id: str | int,
    config: str | Mapping[str, Any],
    software_version: str | None = None,
    **extra: str,
) -> dict[str, str]:
    """Build the ``"hipexo"`` metadata record for :class:`Recorder`.

    ``config`` may be a JSON string or a mapping (serialised with sorted keys);
    ``software_version`` defaults to the installed hipexo version.
    """
    if software_version is None:
        software_version = installed_version()
    config_json = config if isinstance(config, str) else json.dumps(config, sort_keys=True)
    return {
        "subject_code": subject_code,
        "session_id": str(session_id),
        "trial_id": str(trial_id),
        "config": config_json,
        "software_version": software_version,
        **extra,
    }


def _check_metadata(metadata: Mapping[str, str]) -> dict[str, str]:
    missing = [key for key in METADATA_KEYS if key not in metadata]
    if missing:
        raise ValueError(f"recording metadata lacks {missing}; required: {list(METADATA_KEYS)}")
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(f"recording metadata must map str to str; got {key!r}: {value!r}")
    return dict(metadata)


# --------------------------------------------------------------------------- encoding


def _jsonable(value: Any) -> Any:
    """``value`` as plain JSON types, with non-finite floats turned into None."""
    if isinstance(value, float):  # also numpy.float64, a float subclass
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, str | int):  # bool is an int
        return value
    if isinstance(value, Mapping):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, without importing numpy
    if callable(tolist):
        return _jsonable(tolist())
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _encode(spec: TopicSpec, payload: Any, log_time_ns: int) -> bytes:
    """The payload as its channel's JSON, checked against the channel's message type.

    A ``/log`` line given the short way (``{"level": "info", "message": ...}``) is written
    as foxglove.Log, stamped with its log time (:func:`topics.upgrade_log`)."""
    if not isinstance(payload, Mapping):
        raise TypeError(f"payload must be a mapping, got {type(payload).__name__}")
    if spec.message is topics.Log:
        payload = topics.upgrade_log(payload, log_time_ns)
    plain = _jsonable(payload)
    why = topics.check_payload(spec.message, plain)
    if why is not None:
        raise ValueError(f"{spec.schema_name} payload does not fit its schema: {why}")
    return json.dumps(plain, allow_nan=False, separators=(",", ":")).encode()


def part_path(path: str | os.PathLike[str]) -> Path:
    """The temporary name a recording has until it is finished: ``t.mcap`` -> ``t.mcap.part``."""
    path = Path(path)
    return path.with_name(path.name + _PART_SUFFIX)


def _fsync_dir(directory: Path) -> None:
    # A rename is durable only once the directory entry is; not every OS lets us open one.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --------------------------------------------------------------------------- recorder


@dataclass(frozen=True)
class RecordingStats:
    """What :meth:`Recorder.close` wrote."""

    path: Path
    #: Messages written, per topic (every topic of :data:`TOPICS`, zero included).
    messages: dict[str, int]
    #: Messages not written because the queue was full or the recorder closed.
    dropped: int
    #: Messages rejected by the writer: not JSON-serialisable or lacking a required field.
    invalid: int
    #: Size of the finished file.
    bytes: int
    #: Why writing failed (disk full, I/O error), if it did: the file then ends at its last
    #: flush (see :meth:`Recorder.close`).
    failure: str | None = None

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())


@dataclass
class _FlushRequest:
    done: threading.Event = field(default_factory=threading.Event)


_Item = tuple[str, int, int, Mapping[str, Any]] | _FlushRequest | None  # None wakes the writer


class Recorder:
    """Writes one trial's telemetry to one MCAP file from a background thread.

    Use as a context manager (``with Recorder(path, metadata) as rec: rec.record(...)``) or
    call :meth:`start` and :meth:`close`. :meth:`record` is the only method meant for the
    control loop; everything else may block.

    ``path`` is the finished file's name; while recording the data goes to
    :func:`part_path` ``(path)``. An existing ``.part`` file is an interrupted recording
    that has not been recovered yet, so :meth:`start` refuses to overwrite it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, str],
        *,
        queue_size: int = 8192,
        flush_interval_s: float = 0.5,
        chunk_size: int = 256 * 1024,
        compression: Compression = "zstd",
        fsync: bool = True,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be at least 1")
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be positive")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}")
        self.path = Path(path)
        self.part_path = part_path(self.path)
        self._metadata = _check_metadata(metadata)
        self._flush_interval_s = flush_interval_s
        self._chunk_size = chunk_size
        self._compression = _COMPRESSION[compression]
        self._fsync = fsync
        # ~10 s of telemetry at 100 Hz by default: rides out a slow disk, bounds memory.
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=queue_size)
        # itertools.count: next() is atomic in CPython, so producers on several threads
        # get distinct sequence numbers without a lock; gaps in the file show drops.
        self._sequence = {topic: itertools.count() for topic in TOPICS}
        self._channel_ids: dict[str, int] = {}
        self._written = dict.fromkeys(TOPICS, 0)
        self._dropped = 0
        self._dropped_lock = threading.Lock()
        self._invalid = 0
        self._closing = False
        self._closed = False
        self._dirty = False
        self._error: BaseException | None = None
        #: End of the last chunk that reached the disk whole (fsynced): where a failed
        #: recording is cut and sealed.
        self._flushed_offset = 0
        #: The flush before the last: where a seal goes when the last flush ended too near
        #: the file's limit for even the seal's few hundred bytes.
        self._previous_flush = 0
        self._failure: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._file: io.BufferedWriter | None = None
        self._writer: Writer | None = None
        # Log times are Unix-epoch ns but advance with the monotonic clock, so they never go
        # backwards within a trial even if NTP steps the wall clock.
        self._wall0_ns = time.time_ns()
        self._mono0_ns = time.monotonic_ns()

    # -- the loop's side -----------------------------------------------------------

    def now_ns(self) -> int:
        """The recorder's clock: Unix-epoch nanoseconds, monotonic within the trial."""
        return self._wall0_ns + (time.monotonic_ns() - self._mono0_ns)

    def record(
        self, topic: str, payload: Mapping[str, Any], log_time_ns: int | None = None
    ) -> bool:
        """Queue one message; never blocks. Returns False if it was dropped.

        The recorder takes ownership of ``payload``: do not change it afterwards.
        ``log_time_ns`` defaults to :meth:`now_ns`. Raises ValueError for a topic not in
        :data:`TOPICS` (a programming error, found by the first test that records it);
        a payload that cannot be encoded is counted as invalid by the writer instead.
        """
        sequence = self._sequence.get(topic)
        if sequence is None:
            raise ValueError(f"unknown recording topic {topic!r}; accepted: {sorted(TOPICS)}")
        if log_time_ns is None:
            log_time_ns = self.now_ns()
        if self._closing:
            self._count_drop()
            return False
        try:
            self._queue.put_nowait((topic, log_time_ns, next(sequence), payload))
        except queue.Full:
            self._count_drop()
            return False
        return True

    def _count_drop(self) -> None:
        with self._dropped_lock:
            self._dropped += 1

    @property
    def dropped(self) -> int:
        """Messages dropped so far (queue full, or recorded after close)."""
        return self._dropped

    @property
    def invalid(self) -> int:
        return self._invalid

    @property
    def written(self) -> dict[str, int]:
        """Messages written so far, per topic (a snapshot)."""
        return dict(self._written)

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    @property
    def failure(self) -> str | None:
        """Why writing failed (``[Errno 28] No space left on device`` ...), else None.

        Set by the writer thread the moment a write fails; the loop reads it each tick
        and ends the trial (fault ``storage``)."""
        return self._failure

    # -- lifecycle -----------------------------------------------------------------

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Also on KeyboardInterrupt: Ctrl-C must leave a finished file.
        self.close()

    def start(self) -> Recorder:
        """Create the ``.part`` file, write header, metadata and channels, start the writer."""
        if self._thread is not None or self._closed:
            raise RuntimeError("a Recorder can be started once")
        self._open()
        self._thread = threading.Thread(
            target=self._run,
            name=f"recorder:{self.path.name}",
            # A recorder that is never closed must not keep the process alive; its .part
            # file is then recovered like any interrupted recording.
            daemon=True,
        )
        self._thread.start()
        return self

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            # A finished recording is never overwritten, whatever a database says.
            raise FileExistsError(f"{self.path} exists: a recording is never overwritten")
        try:
            # "x": never overwrite an interrupted recording that nobody has recovered yet.
            file = open(self.part_path, "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise FileExistsError(
                f"{self.part_path} exists: an interrupted recording; recover() it first"
            ) from None
        # Marked as being written: recover() in another process refuses it, naming us.
        lock_for_writing(file.fileno())
        self._file = file
        writer = Writer(file, chunk_size=self._chunk_size, compression=self._compression)
        writer.start(profile=_PROFILE, library=_LIBRARY)
        writer.add_metadata(METADATA_NAME, self._metadata)
        for topic, spec in TOPICS.items():
            schema_id = writer.register_schema(
                name=spec.schema_name,
                encoding="jsonschema",
                data=json.dumps(dict(spec.schema)).encode(),
            )
            self._channel_ids[topic] = writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id
            )
        self._writer = writer
        # Header and metadata reach the disk now: they are what recovery needs first.
        file.flush()
        self._previous_flush, self._flushed_offset = self._flushed_offset, file.tell()

    def flush(self, timeout_s: float = 5.0) -> None:
        """Block until everything queued so far is on disk (tests, checkpoints; not the loop)."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            self._raise_if_failed()
            raise RuntimeError("recorder is not running")
        request = _FlushRequest()
        try:
            self._queue.put(request, timeout=timeout_s)
        except queue.Full:
            raise TimeoutError(f"recorder queue stayed full for {timeout_s} s") from None
        if not request.done.wait(timeout_s):
            self._raise_if_failed()
            raise TimeoutError(f"recorder did not flush within {timeout_s} s")

    def close(self, timeout_s: float = 30.0) -> RecordingStats:
        """Write what is queued, finish the file (summary, footer), rename it; return stats.

        Safe to call twice. If writing failed (disk full, I/O error, read-only), the file is
        cut at its last flush and sealed in place (a few bytes: the recovery record, data
        end, footer), after releasing the folder's reserve, and renamed: ``failure`` in the
        stats says why. Raises :class:`RecordingError` only if even that fails; the
        ``.part`` file is then left for :func:`recover`.
        """
        if self._closed:
            return self._stats()
        self._closing = True
        self._stop.set()
        thread = self._thread
        if thread is not None:
            with contextlib.suppress(queue.Full):  # full: the writer is busy, sees _stop anyway
                self._queue.put_nowait(None)
            thread.join(timeout_s)
            if thread.is_alive():
                raise RecordingError(f"recorder thread did not finish within {timeout_s} s")
        elif self._file is None:
            self._open()  # closed without start(): write what was queued all the same
        if self._error is not None:
            self._seal_failed()
            return self._stats()
        try:
            # The writer thread has ended, so this thread is now the only writer. Anything a
            # producer queued between the thread's last look and now is written, not lost.
            # (A record() racing with this very drain can still slip in uncounted; callers
            # stop the loop before closing its recorder.)
            self._drain()
            if self._dropped:
                self._write_message(
                    "/log",
                    now := self.now_ns(),
                    next(self._sequence["/log"]),
                    topics.Log.entry(
                        "warning", f"recorder dropped {self._dropped} messages", now, "recorder"
                    ).payload(),
                )
            self._finish()
        except OSError as exc:
            self._fail(exc)
            self._seal_failed()
        except Exception as exc:
            self._error = exc
            self._raise_if_failed()
        self._closed = True
        return self._stats()

    def _fail(self, exc: BaseException) -> None:
        self._error = exc
        self._failure = str(exc) or type(exc).__name__
        # Room for the recording's end and the trial's outcome, before anything else.
        release_reserve(self.path.parent)

    def _seal_failed(self) -> None:
        """Cut the ``.part`` file at its last whole flush and finish it there, in place.

        What was still queued when writing failed (the end of the trial: the fade to zero,
        its log lines) follows the cut as plain message records, in the room the released
        reserve left; what the failed chunk held (at most one flush interval) is lost.
        """
        tail = self._queued_records()
        assert self._file is not None
        with contextlib.suppress(OSError):
            self._file.close()  # its buffer may not fit any more: it is cut off below
        size = self.part_path.stat().st_size
        try:
            try:
                self._write_seal(tail, size)
            except OSError:
                # No room even for the end of the trial: seal at the cut alone.
                self._dropped += len(tail)
                try:
                    self._write_seal([], size)
                except OSError:
                    # The last flush ended within a seal's size of the file's limit (a
                    # per-file size limit, a disk with no reserve): one flush earlier.
                    self._write_seal([], size, self._previous_flush)
            self._rename_final()
        except OSError as exc:
            raise RecordingError(
                f"recording {self.part_path} failed ({self._failure}) and could not be "
                f"sealed: {exc}"
            ) from exc
        self._closed = True

    def _write_seal(self, tail: list[Message], size_in: int, end: int | None = None) -> None:
        end = self._flushed_offset if end is None else end
        builder = RecordBuilder()
        for record in tail:
            record.write(builder)
        Metadata(
            name=RECOVERY_METADATA_NAME,
            metadata={
                "source": self.part_path.name,
                "bytes_in": str(size_in),
                "bytes_lost": str(max(0, size_in - end)),
                "stopped_by": self._failure or "",
                "messages_after_cut": str(len(tail)),
                "recovered_at_ns": str(time.time_ns()),
            },
        ).write(builder)
        DataEnd(data_section_crc=0).write(builder)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
        with open(self.part_path, "r+b") as fh:
            fh.truncate(end)
            fh.seek(end)
            fh.write(builder.end())  # type: ignore[no-untyped-call]
            fh.write(_MAGIC)
            fh.flush()
            os.fsync(fh.fileno())

    def _queued_records(self) -> list[Message]:
        """Everything still queued, as message records (flush requests are answered)."""
        out: list[Message] = []
        with contextlib.suppress(queue.Empty):
            while True:
                item = self._queue.get_nowait()
                if isinstance(item, _FlushRequest):
                    item.done.set()
                if not isinstance(item, tuple):
                    continue
                topic, log_time_ns, sequence, payload = item
                try:
                    data = _encode(TOPICS[topic], payload, log_time_ns)
                except (TypeError, ValueError, RecursionError):
                    self._invalid += 1
                    continue
                out.append(
                    Message(
                        channel_id=self._channel_ids[topic],
                        sequence=sequence & 0xFFFFFFFF,
                        log_time=log_time_ns,
                        publish_time=log_time_ns,
                        data=data,
                    )
                )
                self._written[topic] += 1
        return out

    def _rename_final(self) -> None:
        # link + unlink, not replace: a file under the final name is never overwritten.
        try:
            os.link(self.part_path, self.path)
        except FileExistsError:
            raise
        except OSError:  # a file system without hard links
            if self.path.exists():
                raise FileExistsError(
                    f"{self.path} exists: a recording is never overwritten"
                ) from None
            os.replace(self.part_path, self.path)
        else:
            self.part_path.unlink()
        if self._fsync:
            _fsync_dir(self.path.parent)

    def _finish(self) -> None:
        assert self._writer is not None and self._file is not None
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._file.close()
        self._rename_final()

    def stats_now(self) -> RecordingStats:
        """What was written so far (after a failed :meth:`close`)."""
        return self._stats()

    def _stats(self) -> RecordingStats:
        size = self.path.stat().st_size if self.path.exists() else 0
        return RecordingStats(
            path=self.path,
            messages=dict(self._written),
            dropped=self._dropped,
            invalid=self._invalid,
            bytes=size,
            failure=self._failure,
        )

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()
            raise RecordingError(
                f"recording {self.part_path} failed: {self._error!r}"
            ) from self._error

    # -- the writer thread ---------------------------------------------------------

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_interval_s
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                self._handle(item)
                if time.monotonic() >= next_flush:
                    self._flush_to_disk()
                    next_flush = time.monotonic() + self._flush_interval_s
                if self._stop.is_set() and self._queue.empty():
                    return
        except OSError as exc:  # disk full, I/O error, read-only: close() seals the file
            self._fail(exc)
        except Exception as exc:  # anything else: keep it for close() to raise
            self._error = exc

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self._handle(item)

    def _handle(self, item: _Item) -> None:
        if item is None:
            return
        if isinstance(item, _FlushRequest):
            self._flush_to_disk()
            item.done.set()
            return
        self._write_message(*item)

    def _write_message(
        self, topic: str, log_time_ns: int, sequence: int, payload: Mapping[str, Any]
    ) -> None:
        assert self._writer is not None
        try:
            data = _encode(TOPICS[topic], payload, log_time_ns)
        except (TypeError, ValueError, RecursionError):
            # A bad payload is the producer's bug; it must not stop the recording.
            self._invalid += 1
            return
        self._writer.add_message(
            channel_id=self._channel_ids[topic],
            log_time=log_time_ns,
            publish_time=log_time_ns,
            data=data,
            sequence=sequence & 0xFFFFFFFF,  # MCAP sequence is uint32
        )
        self._written[topic] += 1
        self._dirty = True

    def _flush_to_disk(self) -> None:
        if not self._dirty:
            return
        assert self._writer is not None and self._file is not None
        # Close the open chunk so it is complete on disk: this bounds what a crash loses.
        self._writer.flush()  # type: ignore[no-untyped-call]
        if self._fsync:
            os.fsync(self._file.fileno())
        self._previous_flush, self._flushed_offset = self._flushed_offset, self._file.tell()
        self._dirty = False


# --------------------------------------------------------------------------- reading


def read_recording(path: str | os.PathLike[str]) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """A finished recording as topic -> [(log_time_ns, payload)], in log-time order.

    Every channel of the file appears, with an empty list if it has no messages.
    """
    result: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        if summary is not None:
            for channel in summary.channels.values():
                result.setdefault(channel.topic, [])
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            result.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    return result


def count_messages(path: str | os.PathLike[str]) -> int:
    """How many messages a finished recording holds, each one read and parsed (so a
    damaged one counts as missing) without keeping them in memory."""
    n = 0
    with open(path, "rb") as file:
        for _schema, _channel, message in make_reader(file).iter_messages():
            json.loads(message.data)
            n += 1
    return n


def read_metadata(path: str | os.PathLike[str], name: str = METADATA_NAME) -> dict[str, str]:
    """The metadata record ``name`` of a recording; KeyError if it has none."""
    with open(path, "rb") as file:
        for record in make_reader(file).iter_metadata():
            if record.name == name:
                return dict(record.metadata)
    raise KeyError(f"{path} has no {name!r} metadata record")


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` found and wrote."""

    path_in: Path
    path_out: Path
    #: The input was already a finished, readable MCAP (the output is a byte copy).
    was_valid: bool
    #: Messages in the output, per topic.
    messages: dict[str, int]
    #: Size of the input.
    bytes_in: int
    #: Bytes at the end of the input that did not form a complete record.
    bytes_lost: int
    #: The whole data section was read (the cut, if any, was in the summary or footer).
    data_complete: bool
    #: Messages taken from a chunk cut short at the end (included in ``messages``).
    salvaged: int = 0
    #: Metadata records carried over.
    metadata_records: int = 0
    #: Why reading stopped, if it stopped early.
    stopped_by: str | None = None

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    def describe(self) -> str:
        if self.was_valid:
            return f"{self.path_in}: already valid, {self.total_messages} messages"
        return (
            f"{self.path_in} -> {self.path_out}: recovered {self.total_messages} messages "
            f"({self.salvaged} from a partial chunk), lost {self.bytes_lost} of "
            f"{self.bytes_in} bytes at the end"
        )


_CHUNK_HEADER = struct.Struct("<QQQI")  # start time, end time, uncompressed size, crc


class _Copier:
    """Re-emits the records of a damaged file into a new Writer, renumbering ids."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schemas: dict[int, int] = {}  # input id -> output id
        self.channels: dict[int, tuple[int, str]] = {}  # input id -> (output id, topic)
        self.messages: dict[str, int] = {}
        self.metadata_records = 0

    def add(self, record: McapRecord) -> int:
        """Copy one record; returns 1 if it was a message that was written."""
        if isinstance(record, Schema):
            if record.id not in self.schemas:
                self.schemas[record.id] = self.writer.register_schema(
                    name=record.name, encoding=record.encoding, data=record.data
                )
        elif isinstance(record, Channel):
            known_schema = record.schema_id == 0 or record.schema_id in self.schemas
            if record.id not in self.channels and known_schema:
                new_id = self.writer.register_channel(
                    topic=record.topic,
                    message_encoding=record.message_encoding,
                    schema_id=self.schemas.get(record.schema_id, 0),
                    metadata=dict(record.metadata),
                )
                self.channels[record.id] = (new_id, record.topic)
        elif isinstance(record, Message):
            target = self.channels.get(record.channel_id)
            if target is None:
                return 0  # its channel record was lost: the data cannot be interpreted
            self.writer.add_message(
                channel_id=target[0],
                log_time=record.log_time,
                data=record.data,
                publish_time=record.publish_time,
                sequence=record.sequence,
            )
            self.messages[target[1]] = self.messages.get(target[1], 0) + 1
            return 1
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
            self.metadata_records += 1
        elif isinstance(record, Attachment):
            self.writer.add_attachment(
                create_time=record.create_time,
                log_time=record.log_time,
                name=record.name,
                media_type=record.media_type,
                data=record.data,
            )
        return 0


def _records_in_chunk_data(data: bytes) -> Iterator[McapRecord]:
    """The schema, channel and message records of decompressed chunk data.

    Stops at the first record that is incomplete, which is how a chunk cut short ends.
    """
    position = 0
    while position + 9 <= len(data):
        opcode = data[position]
        (length,) = struct.unpack_from("<Q", data, position + 1)
        end = position + 9 + length
        if end > len(data):
            return
        body = ReadDataStream(io.BytesIO(data[position + 9 : end]))
        if opcode == Opcode.SCHEMA:
            yield Schema.read(body)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(body)
        elif opcode == Opcode.MESSAGE:
            yield Message.read(body, length)
        position = end


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        return bytes(lz4.frame.decompress(data))
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return list(_records_in_chunk_data(data))


def _partial_chunk_records(tail: bytes) -> list[McapRecord]:
    """Records of a chunk whose end is missing: decompress what is there, keep whole records.

    The bytes are a genuine prefix of what the writer wrote (truncation, not corruption),
    so a streaming decompressor yields a genuine prefix of the chunk's records. zstd and
    lz4 only release whole blocks, so with compression this mostly finds nothing in the
    small chunks the recorder writes; uncompressed chunks give up every whole message.
    """
    try:
        stream = ReadDataStream(io.BytesIO(tail))
        if stream.read1() != Opcode.CHUNK:
            return []
        stream.read8()  # record length
        _start, _end, size, _crc = _CHUNK_HEADER.unpack(stream.read(_CHUNK_HEADER.size))
        compression = stream.read_prefixed_string()
        stream.read8()  # compressed length
        available = tail[stream.count :]
        if compression == "":
            data = available
        elif compression == "zstd":
            data = zstandard.ZstdDecompressor().decompressobj().decompress(available)
        elif compression == "lz4":
            data = lz4.frame.LZ4FrameDecompressor().decompress(available)
        else:
            return []
        return list(_records_in_chunk_data(bytes(data[:size])))
    except Exception:
        # Too little left to make sense of (a cut inside the chunk's header, or garbage).
        return []


def _describe(exc: BaseException) -> str:
    kind = type(exc)
    name = (
        kind.__qualname__
        if kind.__module__ == "builtins"
        else f"{kind.__module__}.{kind.__qualname__}"
    )
    return f"{name}: {exc}" if str(exc) else name


@dataclass
class _Scan:
    """How far a recording reads whole, record by record (:func:`_copy_whole`)."""

    copier: _Copier | None = None  # made once the input's header is known
    good_end: int = 0  # end of the last record that was read whole
    data_complete: bool = False
    finished: bool = False
    stopped_by: str | None = None


def _copy_whole(file: BinaryIO, size: int, writer: Writer) -> _Scan:
    """Copy every record of ``file`` (past its magic) that decodes whole into ``writer``,
    up to the first that does not: the cut."""
    scan = _Scan(good_end=len(_MAGIC))
    reader = StreamReader(file, emit_chunks=True, record_size_limit=size).records
    while True:
        try:
            record = next(reader, None)
            if record is None:
                break
            if isinstance(record, Header):
                writer.start(profile=record.profile, library=record.library)
                scan.copier = _Copier(writer)
                scan.good_end = file.tell()
                continue
            if scan.copier is None:
                raise ValueError("no header record")
            if isinstance(record, Chunk):
                # Decoded whole before anything is copied: a bad chunk adds nothing.
                for inner in _chunk_records(record):
                    scan.copier.add(inner)
            elif isinstance(record, DataEnd):
                scan.data_complete = True
            elif not scan.data_complete:
                # After DataEnd only the summary follows: indexes and repeats.
                scan.copier.add(record)
            scan.good_end = file.tell()
            if isinstance(record, Footer):
                next(reader, None)  # reads the closing magic, or fails on a cut
                scan.good_end = file.tell()
                scan.finished = scan.good_end == size
                break
        except OSError:
            raise  # a failing disk is not a cut in the file
        except Exception as exc:
            # The decoder fails in many ways at a cut (EndOfFile, struct.error,
            # zstd/lz4 errors, a CRC mismatch): all of them mean "the cut is here".
            scan.stopped_by = _describe(exc)
            break
    return scan


def _recovered_path(src: Path, path_out: str | os.PathLike[str] | None) -> Path:
    if path_out is not None:
        return Path(path_out)
    if src.name.endswith(_PART_SUFFIX):
        return src.with_name(src.name[: -len(_PART_SUFFIX)])
    return src


def _place_recovered(src: Path, dst: Path, tmp: Path, was_valid: bool) -> None:
    """The rewrite ``tmp`` to its final name ``dst``; a valid input is kept instead."""
    if was_valid:
        # Keep a valid file byte for byte (its indexes, everything) rather than the rewrite.
        if dst == src:
            tmp.unlink()
        else:
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
    else:
        os.replace(tmp, dst)
        _fsync_dir(dst.parent)


def recover(
    path_in: str | os.PathLike[str], path_out: str | os.PathLike[str] | None = None
) -> RecoveryReport:
    """Turn a truncated MCAP recording into a finished one; report what was kept and lost.

    ``path_out`` defaults to ``path_in`` without its ``.part`` suffix, or to ``path_in``
    itself (rewritten in place) when it has none. The output is written under a temporary
    name and renamed, so an existing file is never left half-written. The input is not
    deleted: remove the ``.part`` file once the report has been stored.

    The input is read record by record with ``mcap``'s StreamReader, which needs no
    footer; the first record that fails to decode marks the cut. Every whole chunk before
    it is kept (CRC-checked), the complete messages at the start of a chunk cut short are
    salvaged, metadata and attachments are carried over, and a ``"hipexo.recovery"``
    metadata record says what happened. A file that is already valid is copied unchanged.
    Raises ValueError if the input is not an MCAP file at all, and
    :class:`RecordingInUse` (touching nothing) if a live recorder still writes it.
    """
    src = Path(path_in)
    live = writer_pid(src)
    if live is not None:
        raise RecordingInUse(
            f"{src} is still being written by process {live} (a trial is recording into "
            "it); nothing was touched: it is finished when that trial ends, or recovered "
            "by its server if that process dies"
        )
    dst = _recovered_path(src, path_out)
    size = src.stat().st_size
    tmp = dst.with_name(dst.name + ".recovering")

    with open(src, "rb") as file, open(tmp, "wb") as out:
        head = file.read(len(_MAGIC))
        # A file cut inside its magic is an empty recording; anything else is not ours.
        if head != _MAGIC[: len(head)]:
            out.close()
            tmp.unlink()
            raise ValueError(f"{src} is not an MCAP file")
        file.seek(0)
        writer = Writer(out, compression=CompressionType.ZSTD)
        scan = _copy_whole(file, size, writer) if len(head) == len(_MAGIC) else _Scan()
        copier = scan.copier
        if copier is None:
            writer.start(profile=_PROFILE, library=_LIBRARY)
            copier = _Copier(writer)
        salvaged = 0
        if not scan.data_complete:
            file.seek(scan.good_end)
            for record in _partial_chunk_records(file.read()):
                salvaged += copier.add(record)
        bytes_lost = size - scan.good_end
        was_valid = scan.finished and scan.data_complete and scan.stopped_by is None
        if not was_valid:
            writer.add_metadata(
                RECOVERY_METADATA_NAME,
                {
                    "source": src.name,
                    "bytes_in": str(size),
                    "bytes_lost": str(bytes_lost),
                    "salvaged_messages": str(salvaged),
                    "stopped_by": scan.stopped_by or "",
                    "recovered_at_ns": str(time.time_ns()),
                },
            )
            writer.finish()  # type: ignore[no-untyped-call]
            out.flush()
            os.fsync(out.fileno())

    _place_recovered(src, dst, tmp, was_valid)
    return RecoveryReport(
        path_in=src,
        path_out=dst,
        was_valid=was_valid,
        messages=dict(copier.messages),
        bytes_in=size,
        bytes_lost=bytes_lost,
        data_complete=scan.data_complete,
        salvaged=salvaged,
        metadata_records=copier.metadata_records,
        stopped_by=scan.stopped_by,
    )
