"""A trial's outcome, stored so that it is never lost: sidecar first, database second.

When a trial ends, :meth:`OutcomeStore.store` writes its outcome - state, fault, summary,
the recording's name, size and checksum, and the replay-buffer snapshot (the patient's
personalization) - to ``recordings/trial-NNNNNN.outcome.json`` beside its recording,
fsynced (file and folder), *before* the database is touched. Only then is the database
updated, in one transaction. A database that is locked (another writer holds it) or full
is retried; what still cannot be stored stays *pending*: a background thread applies it
as soon as the database accepts it, the next trial start applies it first, and at the
latest the next server start does (:meth:`OutcomeStore.apply_sidecars`), with the true
state and cause from the sidecar rather than "the server stopped".

Applying is idempotent: a sidecar is applied only to a trial the database still holds as
``running``. A full disk: the recordings folder's reserve file is released so the sidecar
and the database find room (:func:`controller.recording.recorder.release_reserve`).
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.clinic.recordings import RecordingStore
from app.db import crud
from app.settings import FILE_MODE
from controller.adaptation.adapter import SNAPSHOT_VERSION
from controller.core.messages import TrialState
from controller.recording.recorder import release_reserve

log = logging.getLogger(__name__)

#: Layout version of a sidecar file.
SIDECAR_VERSION = 1
#: How often a pending outcome is tried again while the server runs (s).
RETRY_EVERY_S = 1.0


class DatabaseUnavailable(RuntimeError):
    """The database cannot be written now (locked, full, gone); the message says why."""


def describe_db_error(exc: BaseException) -> str:
    """One line for a database error: ``database is locked``, ``database or disk is full``."""
    orig = getattr(exc, "orig", None)
    text = str(orig if orig is not None else exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


@dataclass(frozen=True)
class Outcome:
    """What the sidecar holds: a finished trial, as the database will store it."""

    trial_id: int
    state: str
    fault: str | None
    summary: dict[str, Any]
    ended_at: str
    recording: dict[str, Any] | None
    snapshots: tuple[bytes, bytes] | None
    bins: tuple[int, int]

    def to_json(self) -> dict[str, Any]:
        return {
            "version": SIDECAR_VERSION,
            "trial_id": self.trial_id,
            "state": self.state,
            "fault": self.fault,
            "ended_at": self.ended_at,
            "summary": self.summary,
            "recording": self.recording,
            "snapshots": (
                [base64.b64encode(b).decode("ascii") for b in self.snapshots]
                if self.snapshots
                else None
            ),
            "bins": list(self.bins),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Outcome:
        snaps = data.get("snapshots")
        bins = data.get("bins") or [0, 0]
        return cls(
            trial_id=int(data["trial_id"]),
            state=str(data["state"]),
            fault=data.get("fault"),
            summary=dict(data.get("summary") or {}),
            ended_at=str(data["ended_at"]),
            recording=data.get("recording"),
            snapshots=(
                (base64.b64decode(snaps[0]), base64.b64decode(snaps[1]))
                if snaps and len(snaps) == 2
                else None
            ),
            bins=(int(bins[0]), int(bins[1])),
        )


def _write_durably(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class OutcomeStore:
    """Sidecar files beside the recordings, and the database they are applied to."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        store: RecordingStore,
        *,
        attempts: int = 1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.sessions = sessions
        self.store = store
        # One try while the trial ends (SQLite itself waits out a lock for its busy timeout,
        # [storage] database_busy_timeout_s): the Stop answers within seconds; the retry
        # thread takes over after that.
        self.attempts = attempts
        self.clock = clock
        self._pending: dict[int, tuple[Outcome, str]] = {}  # trial -> (outcome, why)
        self._lock = threading.Lock()
        self._apply_lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    # --- files --------------------------------------------------------------------------
    def sidecar_path(self, trial_id: int) -> Path:
        rec = self.store.path_for(trial_id)
        return rec.with_name(rec.name.removesuffix(".mcap") + ".outcome.json")

    def read_sidecar(self, trial_id: int) -> Outcome | None:
        path = self.sidecar_path(trial_id)
        try:
            return Outcome.from_json(json.loads(path.read_text()))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.error("trial %d: unreadable outcome file %s (%s)", trial_id, path, exc)
            return None

    def write_sidecar(self, outcome: Outcome) -> Path:
        """The outcome on disk, fsynced; a full disk releases the reserve and tries again."""
        path = self.sidecar_path(outcome.trial_id)
        data = json.dumps(outcome.to_json(), allow_nan=False).encode()
        try:
            _write_durably(path, data)
        except OSError as exc:
            if not release_reserve(self.store.root):
                raise
            log.warning("trial %d: %s; reserve released for its outcome", outcome.trial_id, exc)
            _write_durably(path, data)
        return path

    # --- the one way in: a finished trial -------------------------------------------------
    def store_result(
        self,
        *,
        trial_id: int,
        state: TrialState,
        fault: str | None,
        summary: Mapping[str, Any],
        snapshots: tuple[bytes, bytes] | None,
        bins: tuple[int, int],
    ) -> bool:
        """Store a finished trial: sidecar (durable) first, then the database.

        True if the database holds it now; False if it is pending (the reason is logged
        and kept, see :meth:`pending_reason`).
        """
        rec = None
        try:
            rec = self.store.finish(trial_id)
        except (OSError, ValueError) as exc:
            log.error("trial %d: recording could not be finished: %s", trial_id, exc)
            summary = {**summary, "recording_error": str(exc)}
        if rec is not None and rec.recovered:
            summary = {**summary, "recording_recovered": rec.recovered}
        outcome = Outcome(
            trial_id=trial_id,
            state=state.value,
            fault=fault,
            summary=plain_json(summary),
            ended_at=datetime.now(UTC).isoformat(),
            recording=(
                {"path": rec.relative, "size_bytes": rec.size_bytes, "sha256": rec.sha256}
                if rec is not None
                else None
            ),
            snapshots=snapshots if snapshots and len(snapshots) == 2 else None,
            bins=bins if len(bins) == 2 else (0, 0),
        )
        try:
            self.write_sidecar(outcome)
        except OSError as exc:
            # Not even the sidecar fits: the outcome lives in memory until it is stored.
            log.error("trial %d: outcome file could not be written: %s", trial_id, exc)
        return self._apply_or_pend(outcome, attempts=self.attempts)

    def keep_early(
        self,
        *,
        trial_id: int,
        state: TrialState,
        fault: str | None,
        summary: Mapping[str, Any],
        snapshots: tuple[bytes, bytes] | None,
    ) -> None:
        """The sidecar of a trial whose controller has just reported its end, before its
        recording is checksummed and its final snapshot taken (:meth:`store_result`
        replaces it): a server killed meanwhile keeps the state, the cause and the latest
        periodic snapshot; the next start finishes the recording (:meth:`apply_sidecars`).
        Never raises: the full outcome follows."""
        outcome = Outcome(
            trial_id=trial_id,
            state=state.value,
            fault=fault,
            summary={**plain_json(summary), "kept_early": True},
            ended_at=datetime.now(UTC).isoformat(),
            recording=None,
            snapshots=snapshots if snapshots and len(snapshots) == 2 else None,
            bins=(0, 0),
        )
        try:
            self.write_sidecar(outcome)
        except OSError as exc:
            log.error("trial %d: early outcome file could not be written: %s", trial_id, exc)

    def _apply_or_pend(self, outcome: Outcome, attempts: int) -> bool:
        why = "not tried"
        for attempt in range(attempts):
            try:
                self.apply(outcome)
            except DatabaseUnavailable as exc:
                why = str(exc)
                if "full" in why:
                    release_reserve(self.store.root)
                if attempt + 1 < attempts:
                    time.sleep(0.2 * (attempt + 1))
                continue
            with self._lock:
                self._pending.pop(outcome.trial_id, None)
            return True
        with self._lock:
            self._pending[outcome.trial_id] = (outcome, why)
        log.error(
            "trial %d: outcome not stored in the database yet (%s); kept in %s",
            outcome.trial_id,
            why,
            self.sidecar_path(outcome.trial_id),
        )
        self._start_retrying()
        return False

    def apply(self, outcome: Outcome, delayed: str | None = None) -> bool:
        """Write one outcome to the database (if its trial is still ``running`` there).

        Raises :class:`DatabaseUnavailable` when the database refuses the write.
        """
        with self._apply_lock:
            try:
                with self.sessions() as db:
                    trial = crud.get_trial(db=db, trial_id=outcome.trial_id)
                    if trial.state != TrialState.RUNNING.value:
                        return False  # stored before (or ended by someone else)
                    summary = dict(outcome.summary)
                    why = delayed or self.pending_reason(outcome.trial_id)
                    if why:
                        summary["stored_late"] = {"because": why, "at": _now()}
                    crud.finish_trial(
                        db=db,
                        trial_id=trial.id,
                        state=outcome.state,
                        summary=summary,
                        fault=outcome.fault,
                    )
                    sess = crud.get_session(db=db, session_id=trial.session_id)
                    rec = outcome.recording
                    if (
                        rec is not None
                        and crud.recording_for_trial(db=db, trial_id=trial.id) is None
                    ):
                        crud.add_recording(
                            db=db,
                            trial_id=trial.id,
                            path=rec["path"],
                            size_bytes=int(rec["size_bytes"]),
                            sha256=rec["sha256"],
                        )
                    if outcome.snapshots is not None:
                        crud.add_snapshot(
                            db=db,
                            subject_id=sess.subject_id,
                            session_id=sess.id,
                            trial_id=trial.id,
                            blobs=outcome.snapshots,
                            format_version=SNAPSHOT_VERSION,
                            bins_left=outcome.bins[0],
                            bins_right=outcome.bins[1],
                        )
                    action = {
                        TrialState.COMPLETED.value: "trial_stop",
                        TrialState.ABORTED.value: "trial_abort",
                        TrialState.FAULTED.value: "fault",
                    }.get(outcome.state, "trial_stop")
                    detail: dict[str, Any] = {"fault": outcome.fault}
                    if why:
                        detail["stored_late"] = why
                    crud.audit(
                        db=db,
                        action=action,
                        subject_id=sess.subject_id,
                        session_id=sess.id,
                        trial_id=trial.id,
                        detail=detail,
                    )
                    db.commit()
            except (OperationalError, DBAPIError) as exc:
                raise DatabaseUnavailable(describe_db_error(exc)) from None
            if outcome.snapshots is not None:
                self._prune(sess.id)
            return True

    def _prune(self, session_id: int) -> None:
        """Older snapshots of the visit go once its newest is committed
        (:func:`crud.prune_snapshots`); a failure only delays that to the next trial."""
        try:
            with self.sessions() as db:
                crud.prune_snapshots(db=db, session_id=session_id)
                db.commit()
        except (OperationalError, DBAPIError) as exc:
            log.warning("visit %d: older snapshots not pruned yet: %s", session_id, exc)

    # --- pending outcomes ---------------------------------------------------------------
    def pending(self) -> dict[int, Outcome]:
        with self._lock:
            return {tid: o for tid, (o, _why) in self._pending.items()}

    def pending_reason(self, trial_id: int) -> str | None:
        with self._lock:
            item = self._pending.get(trial_id)
        return item[1] if item is not None else None

    def apply_pending(self) -> list[int]:
        """Try every pending outcome once; the trial ids still pending."""
        for tid, outcome in sorted(self.pending().items()):
            try:
                self.apply(outcome, delayed=self.pending_reason(tid))
            except DatabaseUnavailable as exc:
                with self._lock:
                    self._pending[tid] = (outcome, str(exc))
                continue
            with self._lock:
                self._pending.pop(tid, None)
            log.info("trial %d: pending outcome stored", tid)
        return sorted(self.pending())

    def _start_retrying(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._thread = threading.Thread(target=self._retry, name="outcome-retry", daemon=True)
            self._thread.start()

    def _retry(self) -> None:
        while not self._closing.wait(RETRY_EVERY_S):
            if not self.apply_pending():
                return

    def close(self) -> None:
        """Last try at shutdown; what is still pending waits in its sidecar."""
        self._closing.set()
        with contextlib.suppress(Exception):
            self.apply_pending()

    # --- at server start ----------------------------------------------------------------
    def _with_recording(self, outcome: Outcome) -> Outcome:
        """``outcome`` with its trial's recording finished now (recovered from its
        ``.part`` where the controller could not seal it)."""
        try:
            rec = self.store.finish(outcome.trial_id)
        except (OSError, ValueError) as exc:
            log.error("trial %d: recording could not be finished: %s", outcome.trial_id, exc)
            return outcome
        if rec is None:
            return outcome
        found = {"path": rec.relative, "size_bytes": rec.size_bytes, "sha256": rec.sha256}
        return replace(outcome, recording=found)

    def apply_sidecars(self, trial_ids: list[int]) -> list[int]:
        """Trials the database holds as ``running`` whose sidecar exists: store them with
        the sidecar's state and cause (a previous server could not). Returns those ids."""
        done = []
        for tid in trial_ids:
            outcome = self.read_sidecar(tid)
            if outcome is None:
                continue
            if outcome.recording is None:  # kept early: the recording was not finished
                outcome = self._with_recording(outcome)
            if self.apply(outcome, delayed="the database could not be written when it ended"):
                done.append(tid)
        return done


def plain_json(value: Any) -> Any:
    """``value`` as plain JSON data: non-finite floats become null, numpy values plain
    ones, anything else its text (a summary is never lost to one odd value)."""
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, str | int):
        return value
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return plain_json(tolist())
    return str(value)


def _now() -> str:
    return datetime.now(UTC).isoformat()
