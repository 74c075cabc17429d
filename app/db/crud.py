"""Data functions of the clinic database: validate, write and read subjects, visits, trials,
recordings, replay-buffer snapshots and the audit log.

Every function is keyword-only and takes the caller's ``db`` session. The caller owns the
transaction (it commits or rolls back); functions only flush, so new rows have their ids.
Bad input raises :class:`InvalidInput`, a missing row :class:`NotFound` and a state rule
broken :class:`Conflict`; each names the field concerned (``err.field``) so the API can map
them to 422 / 404 / 409. After a :class:`Conflict` raised by a failed flush (a race on a
unique column) the session must be rolled back.
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
import unicodedata
from collections.abc import Mapping, Sequence
from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session as OrmSession

from app.db.actor import current_actor
from app.db.models import (
    FINAL_TRIAL_STATES,
    AuditLog,
    HeelStrikeCalibration,
    Recording,
    Session,
    Snapshot,
    Subject,
    Trial,
    utcnow,
)
from controller.adaptation.adapter import SnapshotError, check_snapshot
from controller.core.spec import TrialSpec

SUBJECT_CODE_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
AUDIT_ACTION_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
AUDIT_LOG_MAX_LIMIT = 10_000

# Snapshot container: magic, u32 number of blobs, then per blob a u32 length and its bytes,
# all little-endian. The magic tells a hipexo snapshot from stray bytes; the count leaves
# room for more than two parts without a new layout. The sha256 of the whole container is
# stored beside it, so corruption is caught before any blob reaches the runtime.
SNAPSHOT_MAGIC = b"HXS1"
SNAPSHOT_SIDES = 2
_U32 = struct.Struct("<I")


class DomainError(ValueError):
    """Base of the data-layer errors; ``field`` names the input concerned (or None)."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)


class NotFound(DomainError):
    """The referenced row does not exist."""


class Conflict(DomainError):
    """The request breaks a rule of the current state (duplicate, closed, not running)."""


class InvalidInput(DomainError):
    """A value is malformed or out of range."""


# --------------------------------------------------------------------------- validation


def _require_int(value: object, field: str, *, minimum: int | None = None) -> int:
    # bool is an int subclass; True as a count or id is always a caller bug.
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(f"must be an integer, got {type(value).__name__}", field=field)
    if minimum is not None and value < minimum:
        raise InvalidInput(f"must be >= {minimum}, got {value}", field=field)
    if not -(2**63) <= value < 2**63:
        # Beyond a 64-bit integer no row can match, and drivers raise OverflowError.
        raise NotFound(f"{value} is out of range for an id", field=field)
    return value


def _require_float(value: object, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"must be a number, got {type(value).__name__}", field=field)
    out = float(value)
    if not math.isfinite(out):
        raise InvalidInput(f"must be finite, got {out}", field=field)
    return out


def _jsonable(value: Any, field: str) -> Any:
    """``value`` as plain JSON data; non-finite floats become null, numpy values plain ones.

    JSON has no NaN (PostgreSQL rejects it, SQLite would store invalid JSON), and a trial
    summary may legitimately hold an undefined metric: losing the summary would be worse.
    """
    if value is None or isinstance(value, str | bool | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise InvalidInput(f"keys must be strings, got {key!r}", field=field)
            out[key] = _jsonable(item, f"{field}.{key}")
        return out
    if isinstance(value, list | tuple):
        return [_jsonable(item, f"{field}[{i}]") for i, item in enumerate(value)]
    # numpy scalars and arrays, without importing numpy here.
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist(), field)
    if hasattr(value, "item"):
        return _jsonable(value.item(), field)
    raise InvalidInput(f"not JSON-serialisable: {type(value).__name__}", field=field)


def _json_object(value: Mapping[str, Any] | None, field: str) -> dict[str, Any] | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise InvalidInput(f"must be an object, got {type(value).__name__}", field=field)
    out: dict[str, Any] = _jsonable(value, field)
    return out


def validate_subject_code(code: object) -> str:
    """``code`` in its canonical form (Unicode NFKC: a full-width ``Ｐ０１`` is ``P01``) if
    it is a valid pseudonymous subject code, else :class:`InvalidInput`."""
    if isinstance(code, str):
        code = unicodedata.normalize("NFKC", code)
    if not isinstance(code, str) or not SUBJECT_CODE_RE.fullmatch(code):
        raise InvalidInput(
            "must be 1-32 characters, each a letter, digit, '-' or '_'", field="code"
        )
    return code


def subject_code_key(code: str) -> str:
    """What two codes are compared by: NFKC, then case folded. ``P01``, ``p01`` and
    ``Ｐ０１`` are one patient, never three (the wrong patient's buffer is not one typo
    away)."""
    return unicodedata.normalize("NFKC", code).casefold()


def code_taken(existing: Subject, code: str) -> Conflict:
    """The conflict of ``code`` with the subject ``existing`` that holds it (or its case
    or width variant), naming the existing code."""
    if existing.code == code:
        return Conflict(f"a subject with code {code!r} already exists", field="code")
    return Conflict(
        f"a subject with code {existing.code!r} already exists, and {code!r} differs from it "
        f"only in case or width: codes name one patient whatever their case; open "
        f"{existing.code!r} or choose another code",
        field="code",
    )


def _validate_relative_path(path: object) -> str:
    if not isinstance(path, str) or not path.strip():
        raise InvalidInput("must be a non-empty relative path", field="path")
    posix = PurePosixPath(path.replace("\\", "/"))
    # Downloads are served from the recordings folder only: no absolute paths, no escapes.
    if posix.is_absolute() or PureWindowsPath(path).drive or ".." in posix.parts:
        raise InvalidInput("must be relative to the recordings folder, without '..'", field="path")
    return posix.as_posix()


# --------------------------------------------------------------------------- subjects


def create_subject(*, db: OrmSession, code: str) -> Subject:
    """A new subject with the pseudonymous ``code``; a code taken already, also one that
    differs from it only in case or width, is a :class:`Conflict` naming the existing."""
    code = validate_subject_code(code)
    existing = find_subject_like(db=db, code=code)
    if existing is not None:
        raise code_taken(existing, code)
    subject = Subject(code=code, created_at=utcnow())
    db.add(subject)
    try:
        db.flush()
    except IntegrityError as exc:  # another writer took the code between check and insert
        raise Conflict(f"a subject with code {code!r} already exists", field="code") from exc
    # Checked again with this writer's insert in (SQLite holds the write lock from the
    # flush to the commit): two writers racing with P01 and p01 cannot both keep theirs.
    for other in _subjects_like(db, code):
        if other.id != subject.id:
            db.rollback()
            raise code_taken(other, code)
    return subject


def _subjects_like(db: OrmSession, code: str) -> list[Subject]:
    # Stored codes are ASCII (validated in NFKC form), where SQLite's lower() is casefold.
    key = subject_code_key(code)
    return list(db.scalars(select(Subject).where(func.lower(Subject.code) == key)))


def find_subject_like(*, db: OrmSession, code: str) -> Subject | None:
    """The subject whose code equals ``code`` after NFKC and case folding (the exact one
    first, where a database from before this rule holds several)."""
    like = _subjects_like(db, code)
    for s in like:
        if s.code == code:
            return s
    return like[0] if like else None


def get_subject(*, db: OrmSession, subject_id: int) -> Subject:
    subject = db.get(Subject, _require_int(subject_id, "subject_id"))
    if subject is None:
        raise NotFound(f"no subject with id {subject_id}", field="subject_id")
    return subject


def get_subject_by_code(*, db: OrmSession, code: str) -> Subject | None:
    return db.scalars(select(Subject).where(Subject.code == code)).one_or_none()


def list_subjects(*, db: OrmSession) -> list[Subject]:
    return list(db.scalars(select(Subject).order_by(Subject.id)))


# --------------------------------------------------------------------------- sessions


def create_session(
    *,
    db: OrmSession,
    subject_id: int,
    restored_bins: int = 0,
    restored_snapshot_id: int | None = None,
) -> Session:
    """Open a visit of the subject, recording what was restored from which snapshot."""
    subject = get_subject(db=db, subject_id=subject_id)
    restored_bins = _require_int(restored_bins, "restored_bins", minimum=0)
    if restored_snapshot_id is not None:
        snapshot = db.get(Snapshot, _require_int(restored_snapshot_id, "restored_snapshot_id"))
        if snapshot is None:
            raise NotFound(
                f"no snapshot with id {restored_snapshot_id}", field="restored_snapshot_id"
            )
        if snapshot.subject_id != subject.id:
            raise InvalidInput(
                f"snapshot {snapshot.id} belongs to another subject", field="restored_snapshot_id"
            )
    session = Session(
        subject_id=subject.id,
        started_at=utcnow(),
        restored_bins=restored_bins,
        restored_snapshot_id=restored_snapshot_id,
    )
    db.add(session)
    db.flush()
    return session


def get_session(*, db: OrmSession, session_id: int) -> Session:
    session = db.get(Session, _require_int(session_id, "session_id"))
    if session is None:
        raise NotFound(f"no session with id {session_id}", field="session_id")
    return session


def close_session(*, db: OrmSession, session_id: int) -> Session:
    """End the visit; closing it twice is a :class:`Conflict`."""
    session = get_session(db=db, session_id=session_id)
    if session.closed_at is not None:
        raise Conflict(f"session {session.id} is already closed", field="session_id")
    session.closed_at = utcnow()
    db.flush()
    return session


def set_session_zero(
    *, db: OrmSession, session_id: int, left_deg: float, right_deg: float
) -> Session:
    """Store the visit's standing encoder readings (zeroing at donning)."""
    session = get_session(db=db, session_id=session_id)
    if session.closed_at is not None:
        raise Conflict(f"session {session.id} is closed", field="session_id")
    for name, value in (("left_deg", left_deg), ("right_deg", right_deg)):
        v = _require_float(value, name)
        if not -90.0 <= v <= 90.0:
            raise InvalidInput(f"must be within +-90 deg, got {v}", field=name)
    session.zero_left_deg = float(left_deg)
    session.zero_right_deg = float(right_deg)
    session.zeroed_at = utcnow()
    db.flush()
    return session


def redon_session(*, db: OrmSession, session_id: int) -> Session:
    """The cuffs were re-donned within the visit: count a new donning (its zero follows)."""
    session = get_session(db=db, session_id=session_id)
    if session.closed_at is not None:
        raise Conflict(f"session {session.id} is closed", field="session_id")
    session.donning += 1
    db.flush()
    return session


def donning_id(session: Session) -> int:
    """One number per donning of the cuffs: the visit's id and its re-donnings."""
    return session.id * 1000 + session.donning


# ----------------------------------------------------------- heel-strike calibrations


def store_heel_strike_calibration(
    *,
    db: OrmSession,
    subject_id: int,
    session_id: int | None,
    task: str,
    offset_fraction: tuple[float, float],
    strikes: int,
) -> HeelStrikeCalibration:
    """Keep a subject's per-task calibration (per side, fraction of the stride)."""
    for name, value in zip(("left", "right"), offset_fraction, strict=True):
        v = _require_float(value, f"{name}_offset_fraction")
        if not -0.5 < v < 0.5:
            raise InvalidInput(f"must be within (-0.5, 0.5), got {v}", field=f"{name}_offset")
    row = HeelStrikeCalibration(
        subject_id=subject_id,
        session_id=session_id,
        task=task,
        left_offset_fraction=float(offset_fraction[0]),
        right_offset_fraction=float(offset_fraction[1]),
        strikes=int(strikes),
    )
    db.add(row)
    db.flush()
    return row


def latest_heel_strike_calibration(
    *, db: OrmSession, subject_id: int, task: str
) -> HeelStrikeCalibration | None:
    """The subject's newest calibration of ``task``, or None."""
    stmt = (
        select(HeelStrikeCalibration)
        .where(HeelStrikeCalibration.subject_id == subject_id, HeelStrikeCalibration.task == task)
        .order_by(HeelStrikeCalibration.id.desc())
        .limit(1)
    )
    return db.scalars(stmt).first()


# --------------------------------------------------------------------------- trials


def create_trial(*, db: OrmSession, session_id: int, spec: TrialSpec) -> Trial:
    """A new ``running`` trial of ``spec`` (checked, its heel-strike source resolved) in an
    open session."""
    session = get_session(db=db, session_id=session_id)
    if not isinstance(spec, TrialSpec) or spec.heel_strikes is None:
        msg = "a trial needs a checked spec with its heel-strike source"
        raise InvalidInput(msg, field="spec")
    if session.closed_at is not None:
        raise Conflict(f"session {session.id} is closed", field="session_id")
    trial = Trial(
        session_id=session.id,
        task=spec.task.value,
        speed_mps=spec.speed_mps,
        incline_deg=spec.incline_deg,
        adapt=spec.adapt,
        replay=spec.replay,
        assist=spec.assist,
        heel_strikes=spec.heel_strikes.value,
        spec=spec.record(),
        state="running",
        started_at=utcnow(),
    )
    db.add(trial)
    db.flush()
    return trial


def get_trial(*, db: OrmSession, trial_id: int) -> Trial:
    trial = db.get(Trial, _require_int(trial_id, "trial_id"))
    if trial is None:
        raise NotFound(f"no trial with id {trial_id}", field="trial_id")
    return trial


def finish_trial(
    *,
    db: OrmSession,
    trial_id: int,
    state: str,
    summary: Mapping[str, Any] | None = None,
    fault: str | None = None,
) -> Trial:
    """Move a running trial to ``completed``, ``aborted`` or ``faulted``, once."""
    if state not in FINAL_TRIAL_STATES:
        raise InvalidInput(
            f"must be one of {', '.join(FINAL_TRIAL_STATES)}, got {state!r}", field="state"
        )
    if fault is not None and not isinstance(fault, str):
        raise InvalidInput(f"must be text, got {type(fault).__name__}", field="fault")
    clean_summary = _json_object(summary, "summary")
    trial = get_trial(db=db, trial_id=trial_id)
    if trial.state != "running":
        raise Conflict(f"trial {trial.id} is not running (it is {trial.state})", field="trial_id")
    trial.state = state
    trial.ended_at = utcnow()
    trial.summary = clean_summary
    trial.fault = fault
    db.flush()
    return trial


def running_trials(*, db: OrmSession) -> list[Trial]:
    """Trials still marked running (after a crash, the supervisor faults these)."""
    return list(db.scalars(select(Trial).where(Trial.state == "running").order_by(Trial.id)))


def trials_for_subject(*, db: OrmSession, subject_id: int) -> list[Trial]:
    """All trials of the subject over every visit, oldest first."""
    get_subject(db=db, subject_id=subject_id)
    stmt = (
        select(Trial)
        .join(Session, Trial.session_id == Session.id)
        .where(Session.subject_id == subject_id)
        .order_by(Trial.id)
    )
    return list(db.scalars(stmt))


def sessions_for_subject(*, db: OrmSession, subject_id: int) -> list[Session]:
    """Every visit of the subject, oldest first."""
    get_subject(db=db, subject_id=subject_id)
    stmt = select(Session).where(Session.subject_id == subject_id).order_by(Session.id)
    return list(db.scalars(stmt))


def trials_for_session(*, db: OrmSession, session_id: int) -> list[Trial]:
    get_session(db=db, session_id=session_id)
    stmt = select(Trial).where(Trial.session_id == session_id).order_by(Trial.id)
    return list(db.scalars(stmt))


# --------------------------------------------------------------------------- recordings


def add_recording(
    *, db: OrmSession, trial_id: int, path: str, size_bytes: int, sha256: str
) -> Recording:
    """Register the trial's MCAP file (``path`` relative to the recordings folder)."""
    trial = get_trial(db=db, trial_id=trial_id)
    rel = _validate_relative_path(path)
    size = _require_int(size_bytes, "size_bytes", minimum=0)
    if not isinstance(sha256, str) or not SHA256_RE.fullmatch(sha256.lower()):
        raise InvalidInput("must be 64 hexadecimal characters", field="sha256")
    if recording_for_trial(db=db, trial_id=trial.id) is not None:
        raise Conflict(f"trial {trial.id} already has a recording", field="trial_id")
    recording = Recording(
        trial_id=trial.id, path=rel, size_bytes=size, sha256=sha256.lower(), created_at=utcnow()
    )
    db.add(recording)
    try:
        db.flush()
    except IntegrityError as exc:
        raise Conflict(f"trial {trial.id} already has a recording", field="trial_id") from exc
    return recording


def get_recording(*, db: OrmSession, recording_id: int) -> Recording:
    recording = db.get(Recording, _require_int(recording_id, "recording_id"))
    if recording is None:
        raise NotFound(f"no recording with id {recording_id}", field="recording_id")
    return recording


def recording_for_trial(*, db: OrmSession, trial_id: int) -> Recording | None:
    return db.scalars(select(Recording).where(Recording.trial_id == trial_id)).one_or_none()


# --------------------------------------------------------------------------- snapshots


def pack_snapshot_blobs(blobs: Sequence[bytes]) -> bytes:
    """The container holding ``blobs`` in order (see ``SNAPSHOT_MAGIC``)."""
    parts = [SNAPSHOT_MAGIC, _U32.pack(len(blobs))]
    for blob in blobs:
        parts.append(_U32.pack(len(blob)))
        parts.append(bytes(blob))
    return b"".join(parts)


def unpack_snapshot_blobs(data: bytes) -> list[bytes]:
    """The blobs inside a container; a malformed one is :class:`InvalidInput`."""
    view = memoryview(data)
    if bytes(view[:4]) != SNAPSHOT_MAGIC:
        raise InvalidInput("not a hipexo snapshot container (bad magic)", field="data")
    offset = 4
    if len(view) < offset + _U32.size:
        raise InvalidInput("snapshot container truncated (no blob count)", field="data")
    (count,) = _U32.unpack_from(view, offset)
    offset += _U32.size
    blobs: list[bytes] = []
    for i in range(count):
        if len(view) < offset + _U32.size:
            raise InvalidInput(f"snapshot container truncated at blob {i}", field="data")
        (length,) = _U32.unpack_from(view, offset)
        offset += _U32.size
        if len(view) < offset + length:
            raise InvalidInput(f"snapshot container truncated inside blob {i}", field="data")
        blobs.append(bytes(view[offset : offset + length]))
        offset += length
    if offset != len(view):
        raise InvalidInput("snapshot container has trailing bytes", field="data")
    return blobs


def add_snapshot(
    *,
    db: OrmSession,
    subject_id: int,
    session_id: int,
    trial_id: int | None,
    blobs: Sequence[bytes],
    format_version: int,
    bins_left: int,
    bins_right: int,
) -> Snapshot:
    """Store the replay buffers and head weights of both sides (``blobs``: left, right)."""
    subject = get_subject(db=db, subject_id=subject_id)
    session = get_session(db=db, session_id=session_id)
    if session.subject_id != subject.id:
        raise InvalidInput(f"session {session.id} belongs to another subject", field="session_id")
    if trial_id is not None:
        trial = get_trial(db=db, trial_id=trial_id)
        if trial.session_id != session.id:
            raise InvalidInput(f"trial {trial.id} is not in session {session.id}", field="trial_id")
    if (
        isinstance(blobs, bytes | bytearray | memoryview | str)
        or len(blobs) != SNAPSHOT_SIDES
        or not all(isinstance(b, bytes | bytearray | memoryview) for b in blobs)
    ):
        raise InvalidInput("must be two byte strings: left side, right side", field="blobs")
    for side, blob in zip(("left", "right"), blobs, strict=True):
        try:
            check_snapshot(bytes(blob))
        except SnapshotError as exc:
            raise InvalidInput(f"{side} snapshot refused: {exc}", field="blobs") from None
    if any(len(b) >= 2**32 for b in blobs):
        raise InvalidInput("each blob must be smaller than 4 GiB", field="blobs")
    version = _require_int(format_version, "format_version", minimum=1)
    left = _require_int(bins_left, "bins_left", minimum=0)
    right = _require_int(bins_right, "bins_right", minimum=0)
    data = pack_snapshot_blobs([bytes(b) for b in blobs])
    snapshot = Snapshot(
        subject_id=subject.id,
        session_id=session.id,
        trial_id=trial_id,
        created_at=utcnow(),
        format_version=version,
        checksum=hashlib.sha256(data).hexdigest(),
        bins_left=left,
        bins_right=right,
        data=data,
    )
    db.add(snapshot)
    db.flush()
    return snapshot


def latest_snapshot(*, db: OrmSession, subject_id: int) -> Snapshot | None:
    """The subject's newest snapshot: the last one stored (by its id, a sequence), not
    the latest ``created_at`` - a wall clock stepped back must not resume an older one."""
    stmt = (
        select(Snapshot)
        .where(Snapshot.subject_id == subject_id)
        .order_by(Snapshot.id.desc())
        .limit(1)
    )
    return db.scalars(stmt).first()


def prune_snapshots(*, db: OrmSession, session_id: int) -> list[int]:
    """Delete the visit's snapshots older than its newest; the ids deleted.

    What a clinician can resume from is kept: the visit's newest snapshot (the next
    trial of the visit starts from it, a later visit resumes from it) and any snapshot a
    visit records it resumed from (``restored_snapshot_id``). Call it once the newest is
    committed, so a failed write never leaves a visit without one. A pruned trial keeps
    its bin count in its summary (``replay_bins``: left, right) for the visit's history.
    """
    session = get_session(db=db, session_id=session_id)
    snaps = list(
        db.scalars(
            select(Snapshot).where(Snapshot.session_id == session.id).order_by(Snapshot.id.desc())
        )
    )
    if len(snaps) < 2:
        return []
    resumed = set(
        db.scalars(
            select(Session.restored_snapshot_id).where(Session.restored_snapshot_id.is_not(None))
        )
    )
    gone = []
    for snap in snaps[1:]:
        if snap.id in resumed:
            continue
        trial = db.get(Trial, snap.trial_id) if snap.trial_id is not None else None
        if trial is not None and "replay_bins" not in (trial.summary or {}):
            trial.summary = {
                **(trial.summary or {}),
                "replay_bins": [snap.bins_left, snap.bins_right],
            }
        db.delete(snap)
        gone.append(snap.id)
    db.flush()
    return gone


def snapshot_blobs(snapshot: Snapshot) -> list[bytes]:
    """The snapshot's blobs ``[left, right]``, after checking the stored checksum."""
    data = bytes(snapshot.data)
    if hashlib.sha256(data).hexdigest() != snapshot.checksum:
        raise InvalidInput(
            f"snapshot {snapshot.id} is corrupt (checksum mismatch)", field="checksum"
        )
    blobs = unpack_snapshot_blobs(data)
    if len(blobs) != SNAPSHOT_SIDES:
        raise InvalidInput(
            f"snapshot {snapshot.id} holds {len(blobs)} blobs, expected {SNAPSHOT_SIDES}",
            field="data",
        )
    return blobs


# --------------------------------------------------------------------------- audit log


def audit(
    *,
    db: OrmSession,
    action: str,
    subject_id: int | None = None,
    session_id: int | None = None,
    trial_id: int | None = None,
    detail: Mapping[str, Any] | None = None,
) -> AuditLog:
    """Append an entry to the audit log (``action``: e.g. ``trial_start``, ``estop``).

    The entry names who acted (:func:`app.db.actor.current_actor`: API or dashboard and
    the client's address, or the server itself)."""
    if not isinstance(action, str) or not AUDIT_ACTION_RE.fullmatch(action):
        raise InvalidInput(
            "must be 1-32 lower-case letters, digits or '_', starting with a letter",
            field="action",
        )
    # Unknown ids would fail as an opaque foreign-key error at flush; name the field instead.
    if subject_id is not None:
        get_subject(db=db, subject_id=subject_id)
    if session_id is not None:
        get_session(db=db, session_id=session_id)
    if trial_id is not None:
        get_trial(db=db, trial_id=trial_id)
    actor = current_actor()
    entry = AuditLog(
        at=utcnow(),
        action=action,
        actor=actor.source,
        client_addr=actor.client,
        subject_id=subject_id,
        session_id=session_id,
        trial_id=trial_id,
        detail=_json_object(detail, "detail"),
    )
    db.add(entry)
    db.flush()
    return entry


def audit_log(*, db: OrmSession, limit: int = 100) -> list[AuditLog]:
    """The newest ``limit`` audit entries, newest first."""
    limit = _require_int(limit, "limit", minimum=1)
    limit = min(limit, AUDIT_LOG_MAX_LIMIT)
    stmt = select(AuditLog).order_by(AuditLog.id.desc()).limit(limit)  # by sequence, not clock
    return list(db.scalars(stmt))
