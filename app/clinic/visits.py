"""The visit side of the clinic service: subjects, visits, export, history, progress, review.

Every method opens its own transaction and returns plain data (dicts and dataclasses the
API and the page both render), raising :mod:`app.db.crud` errors whose message is one
sentence a clinician can act on: :class:`~app.db.crud.InvalidInput` (422),
:class:`~app.db.crud.NotFound` (404), :class:`~app.db.crud.Conflict` (409).

The trial side (start, stop, E-STOP, storing a finished trial) is :mod:`app.clinic.service`;
both share the database session factory and the :class:`RecordingStore`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.clinic import report
from app.clinic.outcomes import OutcomeStore
from app.clinic.recordings import RecordingStore
from app.db import crud
from app.db.models import AuditLog, Snapshot, Trial
from app.db.models import Session as Visit
from app.settings import DIR_MODE, FILE_MODE
from controller.adaptation.adapter import SideAdapter, SnapshotError
from controller.core.config import AdaptationConfig, Config
from controller.core.messages import SIDES, BinInfo, TrialState, parse_bin_key
from controller.core.tasks import Task
from controller.recording.recorder import read_recording

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
#: The torque reference of a task: (task, speed m/s, phase % array) -> torque N·m array.
TorqueReference = Callable[[str, float, FloatArray], FloatArray]


def _state(text: str) -> TrialState:
    return TrialState(text)


#: A trial's kind, beside its state everywhere a trial is shown.
TrialKind = Literal["transparent", "assisted"]
TRANSPARENT: Final = "transparent"
ASSISTED: Final = "assisted"


def trial_kind(assist: bool) -> TrialKind:
    """``"assisted"``, or ``"transparent"`` for a trial that commands no torque."""
    return ASSISTED if assist else TRANSPARENT


def walking_time_s(t: Trial, rate_hz: float) -> float | None:
    """How long the patient walked in the trial, the one duration every view shows.

    The 100 Hz loop's ticks at its rate: from the first tick to the last, so neither the
    runtime's start nor the stop's bookkeeping counts (the live page's "Walking" is the
    same clock: the newest telemetry sample's tick time). A trial without a loop summary
    (recovered after a crash) is measured by its timestamps.
    """
    summary = t.summary if isinstance(t.summary, dict) else {}
    loop = summary.get("loop")
    ticks = loop.get("ticks") if isinstance(loop, dict) else None
    if isinstance(ticks, int) and ticks > 0:
        return round(ticks / rate_hz, 1)
    if t.ended_at is not None:
        return round((t.ended_at - t.started_at).total_seconds(), 1)
    return None


@dataclass(frozen=True, kw_only=True)
class TrialRow:
    """A trial as History lists it."""

    # The one declaration of a History row: the API's ``VisitTrial`` response model is
    # built from these fields (app.api.schemas.response_model), each field's
    # ``description`` its documentation; the order is the API's.
    id: int
    session_id: int
    task: Task
    speed_mps: float
    incline_deg: float
    state: TrialState
    kind: TrialKind = ASSISTED
    started_at: str
    duration_s: float | None = field(
        metadata={"description": "walking time: the loop's ticks at its rate (s)"}
    )
    updates: int | None
    label_phase_rmse_pct: float | None = field(
        default=None,
        metadata={
            "description": "phase RMSE against the heel-strike labels, last 20 s (%): every device"
        },
    )
    torque_label_rmse_nm: float | None = field(
        default=None,
        metadata={
            "description": "commanded torque against the profile at the labelled phase "
            "(N·m); null for a transparent trial"
        },
    )
    bins: int | None = field(
        default=None, metadata={"description": "bins in the replay buffer at the trial's end"}
    )
    phase_rmse_pct: float | None = field(
        metadata={"description": "phase RMSE against the simulator's truth (%): simulation only"}
    )
    torque_rmse_nm: float | None = field(
        metadata={
            "description": "torque against the profile at the true phase (N·m): simulation only"
        }
    )
    recording_id: int | None
    fault: str | None

    @property
    def simulated(self) -> bool:
        """True where the simulator's truth exists (never on a real device)."""
        return self.phase_rmse_pct is not None or self.torque_rmse_nm is not None

    @property
    def plotted(self) -> bool:
        """Progress plots completed assisted trials; transparent and aborted are listed."""
        return self.state is TrialState.COMPLETED and self.kind == ASSISTED


@dataclass(frozen=True)
class BringUp:
    """A visit's bring-up results: its zero and every direction check, oldest first."""

    zero_left_deg: float | None = None
    zero_right_deg: float | None = None
    zeroed_at: str | None = None
    #: Each: {"side", "agrees", "motion_deg", "at"} (and what else the check reported).
    direction_checks: tuple[dict[str, Any], ...] = ()

    @property
    def zeroed(self) -> bool:
        return self.zeroed_at is not None


@dataclass(frozen=True)
class VisitRow:
    id: int
    started_at: str
    closed_at: str | None
    restored_bins: int
    trials: tuple[TrialRow, ...]
    #: The subject's own visit count: 1 = the subject's first visit.
    number: int = 1
    bringup: BringUp = field(default_factory=BringUp)


@dataclass(frozen=True)
class Progress:
    """Per completed assisted trial across visits, in trial order (NaN where unknown).

    ``label_phase_rmse_pct``, ``torque_label_rmse_nm``, ``updates`` and ``bins`` exist on
    every device; ``phase_rmse_pct`` and ``torque_rmse_nm`` (against the simulator's
    truth) only in simulation. ``left_out`` lists the finished trials not plotted, with
    the reason (transparent, aborted, faulted).
    """

    trial_ids: tuple[int, ...]
    session_ids: tuple[int, ...]
    phase_rmse_pct: tuple[float, ...]
    torque_rmse_nm: tuple[float, ...]
    label_phase_rmse_pct: tuple[float, ...] = ()
    torque_label_rmse_nm: tuple[float, ...] = ()
    updates: tuple[float, ...] = ()
    bins: tuple[float, ...] = ()
    visit_numbers: tuple[int, ...] = ()
    left_out: tuple[tuple[int, str], ...] = ()

    @property
    def simulated(self) -> bool:
        return any(math.isfinite(v) for v in (*self.phase_rmse_pct, *self.torque_rmse_nm))


@dataclass(frozen=True)
class Review:
    """What a finished trial recorded: per leg, in seconds from its first sample."""

    trial_id: int
    task: str
    speed_mps: float
    t_s: FloatArray
    #: side -> commanded torque (N·m); reference torque at the true phase (NaN if none).
    torque_nm: dict[str, FloatArray]
    reference_nm: dict[str, FloatArray]
    phase_pct: dict[str, FloatArray]
    truth_pct: dict[str, FloatArray]
    #: (t_s, side, latency_ms) of every adaptation update.
    updates: tuple[tuple[float, str, float], ...]
    torque_rmse_nm: dict[str, float] = field(default_factory=dict)
    kind: str = ASSISTED
    state: TrialState = TrialState.COMPLETED
    #: Walking time (:func:`walking_time_s`), the duration every view shows.
    duration_s: float | None = None
    #: Torque against the profile at the heel-strike-labelled phase, per leg (N·m).
    torque_label_rmse_nm: dict[str, float] = field(default_factory=dict)
    #: Recorded heel strikes per leg (seconds from the first sample).
    heel_strikes_s: dict[str, FloatArray] = field(default_factory=dict)


@dataclass(frozen=True)
class ExportFile:
    path: Path
    filename: str


def recording_name(subject_code: str, visit_number: int, trial_id: int) -> str:
    """A recording's name outside the store (downloads, the export): subject code, visit
    and History's trial number, e.g. ``HEMI-007_visit02_trial04.mcap``."""
    return f"{subject_code}_visit{visit_number:02d}_trial{trial_id:02d}.mcap"


def export_name(subject_code: str, visit_number: int) -> str:
    return f"{subject_code}_visit{visit_number:02d}.zip"


#: A Foxglove layout for the recordings of an export: torque tracking per leg (commanded,
#: what the profile asked for at the estimated phase, the reference at the true phase in
#: simulation), phase, hip angles, update latency and the log (``/log`` is foxglove.Log,
#: what the Log panel reads). Foxglove opens it with "Import layout" (layouts are JSON:
#: configById panel settings + a split "layout" tree of panel ids).
def foxglove_layout() -> dict[str, Any]:
    def plot(title: str, paths: list[str]) -> dict[str, Any]:
        return {
            "title": title,
            "paths": [
                {"value": p, "enabled": True, "timestampMethod": "receiveTime"} for p in paths
            ],
            "showLegend": True,
            "isSynced": True,
        }

    return {
        "configById": {
            "Plot!torque": plot(
                "Left torque (N·m): commanded, requested, reference",
                [
                    "/torque/command.left_nm",
                    "/torque/command.left_requested_nm",
                    "/sim/truth.left_reference_nm",
                ],
            ),
            "Plot!torque_right": plot(
                "Right torque (N·m): commanded, requested, reference",
                [
                    "/torque/command.right_nm",
                    "/torque/command.right_requested_nm",
                    "/sim/truth.right_reference_nm",
                ],
            ),
            "Plot!phase": plot(
                "Gait phase (%)",
                [
                    "/phase/estimate.left_pct",
                    "/sim/truth.left_phase_pct",
                    "/phase/estimate.right_pct",
                    "/sim/truth.right_phase_pct",
                ],
            ),
            "Plot!hip": plot("Hip angle (deg)", ["/hip/angles.left_deg", "/hip/angles.right_deg"]),
            "Plot!latency": plot("Update latency (ms)", ["/adaptation/update.latency_ms"]),
            "RosOut!log": {"searchTerms": [], "minLogLevel": 1, "topicToRender": "/log"},
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "first": {
                "direction": "column",
                "first": {
                    "direction": "column",
                    "first": "Plot!torque",
                    "second": "Plot!torque_right",
                },
                "second": "Plot!phase",
                "splitPercentage": 67,
            },
            "second": {
                "direction": "column",
                "first": {"direction": "column", "first": "Plot!hip", "second": "Plot!latency"},
                "second": "RosOut!log",
                "splitPercentage": 70,
            },
            "splitPercentage": 60,
        },
    }


def _pruned_bins(summary: Any) -> int | None:
    """A trial's bins after its snapshot was pruned (``crud.prune_snapshots``)."""
    kept = summary.get("replay_bins") if isinstance(summary, dict) else None
    if isinstance(kept, list) and all(isinstance(v, int) for v in kept):
        return sum(kept)
    return None


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _num_or_nan(value: Any) -> float:
    v = _num(value)
    return math.nan if v is None else v


def _rms(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _trial_dict(_db: Session, t: Trial) -> dict[str, Any]:
    return {
        "id": t.id,
        "session_id": t.session_id,
        "task": t.task,
        "speed_mps": t.speed_mps,
        "incline_deg": t.incline_deg,
        "adapt": t.adapt,
        "replay": t.replay,
        "heel_strikes": t.heel_strikes,
        "state": t.state,
        "kind": trial_kind(t.assist),
        "started_at": t.started_at.isoformat(),
        "ended_at": t.ended_at.isoformat() if t.ended_at else None,
        "summary": t.summary,
        "fault": t.fault,
        "spec": t.spec,
    }


def _labels_at(t: FloatArray, heel_strikes_s: FloatArray) -> FloatArray:
    """The backward labels (0 -> 100 % between consecutive heel strikes) at times ``t``;
    NaN before the first and after the last heel strike."""
    out = np.full(len(t), math.nan)
    for a, b in zip(heel_strikes_s[:-1], heel_strikes_s[1:], strict=True):
        if b <= a:
            continue
        inside = (t >= a) & (t < b)
        out[inside] = (t[inside] - a) / (b - a) * 100.0
    return out


def _visit_dict(sess: Visit, number: int) -> dict[str, Any]:
    return {
        "id": sess.id,
        "subject_id": sess.subject_id,
        "number": number,
        "restored_bins": sess.restored_bins,
        "started_at": sess.started_at,
        "closed_at": sess.closed_at,
    }


def _bringup(db: Session, sess: Visit) -> BringUp:
    """The visit's zero (its columns) and every direction check (the audit log)."""
    rows = db.scalars(
        select(AuditLog)
        .where(AuditLog.session_id == sess.id, AuditLog.action == "direction_check")
        .order_by(AuditLog.id)
    )
    checks = tuple({**(r.detail or {}), "at": r.at.strftime("%Y-%m-%d %H:%M:%S")} for r in rows)
    return BringUp(
        zero_left_deg=sess.zero_left_deg,
        zero_right_deg=sess.zero_right_deg,
        zeroed_at=sess.zeroed_at.strftime("%Y-%m-%d %H:%M:%S") if sess.zeroed_at else None,
        direction_checks=checks,
    )


class Visits:
    """Subjects and visits; ``running_trial()`` says which trial the runtime owns now."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        store: RecordingStore,
        running_trial: Callable[[], int | None],
        exports_dir: Path,
        reference: TorqueReference | None = None,
        rate_hz: float = 100.0,
        config: Config | None = None,
    ) -> None:
        self.sessions = sessions
        #: The configuration in force (its hash goes into the visit report).
        self.config = config
        self.rate_hz = rate_hz
        self.store = store
        self._running_trial = running_trial
        self.exports_dir = exports_dir
        self.reference = reference
        #: (trial, sha256) -> torque RMSE against the truth and the labels (N·m).
        self._torque_rmse: dict[tuple[int, str], tuple[float, float]] = {}

    # --- subjects and visits --------------------------------------------------------
    def subject_by_code(self, code: str, create: bool = False) -> dict[str, Any]:
        """The subject with this code (created when asked); refusals name the code."""
        code = code.strip() if isinstance(code, str) else code
        if not code:
            raise crud.InvalidInput(
                "enter the subject's pseudonymous code first (e.g. S014)", field="code"
            )
        typed = code
        try:
            code = crud.validate_subject_code(code)
        except crud.InvalidInput:
            raise crud.InvalidInput(
                f"{code!r} is not a valid subject code: use 1-32 letters, digits, '-' or '_' "
                "(a pseudonym, never a name)",
                field="code",
            ) from None
        with self.sessions() as db:
            # p01 or Ｐ０１ asked, P01 stored: the clinician is told, never given a second
            # patient (nor, silently, one whose code they did not type).
            like = crud.find_subject_like(db=db, code=code)
            if like is not None and like.code != typed:
                raise crud.code_taken(like, typed)
            subject = like
            created = subject is None
            if subject is None:
                if not create:
                    raise crud.NotFound(f"no subject with code {code!r}", field="code")
                subject = crud.create_subject(db=db, code=code)
                crud.audit(db=db, action="subject_create", subject_id=subject.id)
                db.commit()
            return {"id": subject.id, "code": subject.code, "created": created}

    def start_session(self, subject_id: int, resume: bool = True) -> dict[str, Any]:
        """Open the subject's next visit, or continue the one still open.

        One open visit per subject: while one is open, starting a session hands it back
        (``resumed_open`` true, ``resume`` ignored); close it to begin a new one.
        """
        with self.sessions() as db:
            crud.get_subject(db=db, subject_id=subject_id)
            visits = crud.sessions_for_subject(db=db, subject_id=subject_id)
            still_open = [v for v in visits if v.closed_at is None]
            if still_open:
                sess = still_open[-1]
                return {
                    **_visit_dict(sess, visits.index(sess) + 1),
                    "resumed_open": True,
                    "zeroed": sess.zeroed_at is not None,
                }
            snap = crud.latest_snapshot(db=db, subject_id=subject_id) if resume else None
            restored = snap.bins_left + snap.bins_right if snap is not None else 0
            sess = crud.create_session(
                db=db,
                subject_id=subject_id,
                restored_bins=restored,
                restored_snapshot_id=snap.id if snap is not None else None,
            )
            crud.audit(
                db=db,
                action="session_start",
                subject_id=subject_id,
                session_id=sess.id,
                detail={"resume": resume, "restored_bins": restored},
            )
            db.commit()
            return {
                **_visit_dict(sess, len(visits) + 1),
                "resumed_open": False,
                "zeroed": False,
            }

    def visit_bins(self, session_id: int) -> dict[str, tuple[BinInfo, ...]]:
        """The replay buffer a visit's next trial starts from, per leg, as the manifold
        draws it: the visit's latest snapshot, else the one it resumed from (none for a
        fresh start). Restored bins are shown as soon as the visit starts."""
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            latest = crud.latest_snapshot(db=db, subject_id=sess.subject_id)
            if latest is None or (
                latest.session_id != sess.id and latest.id != sess.restored_snapshot_id
            ):
                return {}
            blobs = crud.snapshot_blobs(latest)
        out: dict[str, tuple[BinInfo, ...]] = {}
        for i, blob in enumerate(blobs):
            try:
                adapter = SideAdapter.restore(AdaptationConfig(), blob)
            except SnapshotError:
                log.warning("visit %d: snapshot %d unreadable for the manifold", session_id, i)
                continue
            side = SIDES[adapter.side] if adapter.side in (0, 1) else SIDES[i % 2]
            out[side] = tuple(
                BinInfo(
                    key=parse_bin_key(str(b["key"])) or (0, 0, 0),
                    latent=(float(b["latent"][0]), float(b["latent"][1]), float(b["latent"][2])),
                    rmse_pct=float(b["rmse_pct"]),
                )
                for b in adapter.bin_table()
            )
        return out

    def visit_number(self, session_id: int) -> int:
        """The visit's number among its subject's visits (1 = the first)."""
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            ids = [v.id for v in crud.sessions_for_subject(db=db, subject_id=sess.subject_id)]
            return ids.index(sess.id) + 1

    def close_session(self, session_id: int) -> dict[str, Any]:
        """End the visit; refused while one of its trials runs, or if already closed."""
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            running = self._running_trial()
            if running is not None:
                trial = crud.get_trial(db=db, trial_id=running)
                if trial.session_id == session_id:
                    raise crud.Conflict(
                        f"trial {running} is still running: stop it before closing the visit",
                        field="session_id",
                    )
            if sess.closed_at is not None:
                raise crud.Conflict(f"visit {session_id} is already closed", field="session_id")
            sess = crud.close_session(db=db, session_id=session_id)
            snap = crud.latest_snapshot(db=db, subject_id=sess.subject_id)
            crud.audit(
                db=db,
                action="session_close",
                subject_id=sess.subject_id,
                session_id=sess.id,
                detail={"snapshot_id": snap.id if snap else None},
            )
            db.commit()
            ids = [v.id for v in crud.sessions_for_subject(db=db, subject_id=sess.subject_id)]
            return _visit_dict(sess, ids.index(sess.id) + 1)

    def recover_interrupted(self, outcomes: OutcomeStore | None = None) -> list[int]:
        """Trials a dead server left ``running``: the outcome in their sidecar stored
        (state and cause as they ended); the others aborted, their recordings recovered.

        Called once at server start, before the runtime exists. Returns the trial ids.
        """
        done = []
        if outcomes is not None:
            with self.sessions() as db:
                running = [t.id for t in crud.running_trials(db=db)]
            done += outcomes.apply_sidecars(running)
        with self.sessions() as db:
            for trial in crud.running_trials(db=db):
                note = "the server stopped while the trial ran"
                rec = self.store.finish(trial.id)
                if rec is not None and rec.recovered:
                    note += f"; {rec.recovered}"
                crud.finish_trial(
                    db=db,
                    trial_id=trial.id,
                    state=TrialState.ABORTED.value,
                    summary={"recovered_at": datetime.now(UTC).isoformat()},
                    fault=note,
                )
                if rec is not None and crud.recording_for_trial(db=db, trial_id=trial.id) is None:
                    crud.add_recording(
                        db=db,
                        trial_id=trial.id,
                        path=rec.relative,
                        size_bytes=rec.size_bytes,
                        sha256=rec.sha256,
                    )
                crud.audit(
                    db=db,
                    action="fault",
                    trial_id=trial.id,
                    session_id=trial.session_id,
                    detail={"fault": note},
                )
                done.append(trial.id)
            db.commit()
        return done

    # --- export ---------------------------------------------------------------------
    def export_session(
        self,
        session_id: int,
        trial_public: Callable[[Session, Trial], dict[str, Any]] | None = None,
    ) -> ExportFile:
        """Write the visit's zip (MCAP files, session.json, a Foxglove layout, the visit
        report as PDF and HTML), owner-only; an open or a closed visit.

        ``trial_public`` renders a trial for session.json (the API passes its TrialPublic;
        by default the trial's columns).
        Refused while a trial of the visit runs: its recording is not finished yet.
        """
        self.exports_dir.mkdir(parents=True, exist_ok=True, mode=DIR_MODE)
        self.exports_dir.chmod(DIR_MODE)
        visit_report = self.visit_report(session_id)  # before the export's audit entry
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            subject = crud.get_subject(db=db, subject_id=sess.subject_id)
            trials = crud.trials_for_session(db=db, session_id=session_id)
            running = self._running_trial()
            if running is not None and any(t.id == running for t in trials):
                raise crud.Conflict(
                    f"trial {running} is still recording: stop it, then export the visit",
                    field="session_id",
                )
            numbers = [v.id for v in crud.sessions_for_subject(db=db, subject_id=subject.id)]
            number = numbers.index(sess.id) + 1
            name = export_name(subject.code, number)
            final = self.exports_dir / name
            tmp = final.with_name(final.name + ".tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
            listing = []
            with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
                for t in trials:
                    pub = (trial_public or _trial_dict)(db, t)
                    rec = crud.recording_for_trial(db=db, trial_id=t.id)
                    if rec is not None:
                        try:
                            path = self.store.resolve(rec.path)
                        except crud.NotFound:
                            pub["recording_missing"] = True
                        else:
                            arcname = f"recordings/{recording_name(subject.code, number, t.id)}"
                            zf.write(path, arcname=arcname)
                            pub["recording_file"] = arcname
                            pub["recording_sha256"] = rec.sha256
                    listing.append(pub)
                bringup = _bringup(db, sess)
                meta = {
                    "subject_code": subject.code,
                    "session_id": sess.id,
                    "visit_number": number,
                    "bringup": {
                        "zero": {
                            "left_deg": bringup.zero_left_deg,
                            "right_deg": bringup.zero_right_deg,
                            "at": bringup.zeroed_at,
                        },
                        "direction_checks": list(bringup.direction_checks),
                    },
                    "started_at": sess.started_at.isoformat(),
                    "closed_at": sess.closed_at.isoformat() if sess.closed_at else None,
                    "restored_bins": sess.restored_bins,
                    "foxglove_layout": "foxglove-layout.json",
                    "report_pdf": visit_report.filename,
                    "report_html": visit_report.html_filename,
                    "trials": listing,
                }
                zf.writestr("session.json", json.dumps(meta, indent=2))
                zf.writestr("foxglove-layout.json", json.dumps(foxglove_layout(), indent=2))
                zf.writestr(visit_report.filename, visit_report.pdf)
                zf.writestr(visit_report.html_filename, visit_report.html)
            os.replace(tmp, final)
            final.chmod(FILE_MODE)
            crud.audit(db=db, action="export", subject_id=subject.id, session_id=sess.id)
            db.commit()
        return ExportFile(path=final, filename=name)

    # --- history and progress -------------------------------------------------------
    def history(self, subject_id: int) -> list[VisitRow]:
        """Every visit of the subject (oldest first) with its trials."""
        with self.sessions() as db:
            crud.get_subject(db=db, subject_id=subject_id)
            trials = crud.trials_for_subject(db=db, subject_id=subject_id)
            by_session: dict[int, list[TrialRow]] = {}
            for t in trials:
                by_session.setdefault(t.session_id, []).append(self._trial_row(db, t))
            visits = []
            for n, sess in enumerate(crud.sessions_for_subject(db=db, subject_id=subject_id)):
                visits.append(
                    VisitRow(
                        id=sess.id,
                        started_at=sess.started_at.strftime("%Y-%m-%d %H:%M"),
                        closed_at=(
                            sess.closed_at.strftime("%Y-%m-%d %H:%M") if sess.closed_at else None
                        ),
                        restored_bins=sess.restored_bins,
                        trials=tuple(by_session.get(sess.id, [])),
                        number=n + 1,
                        bringup=_bringup(db, sess),
                    )
                )
            return visits

    def progress(self, subject_id: int) -> Progress:
        """Completed assisted trials, plotted; transparent and aborted ones only listed."""
        visits = self.history(subject_id)
        number = {v.id: v.number for v in visits}
        finished = [t for v in visits for t in v.trials if t.state.final]
        rows = [t for t in finished if t.plotted]
        left_out = tuple(
            (t.id, TRANSPARENT if t.kind == TRANSPARENT else t.state.value)
            for t in finished
            if not t.plotted
        )

        def col(values: list[float | int | None]) -> tuple[float, ...]:
            return tuple(float(v) if v is not None else math.nan for v in values)

        return Progress(
            trial_ids=tuple(t.id for t in rows),
            session_ids=tuple(t.session_id for t in rows),
            phase_rmse_pct=col([t.phase_rmse_pct for t in rows]),
            torque_rmse_nm=col([t.torque_rmse_nm for t in rows]),
            label_phase_rmse_pct=col([t.label_phase_rmse_pct for t in rows]),
            torque_label_rmse_nm=col([t.torque_label_rmse_nm for t in rows]),
            updates=col([t.updates for t in rows]),
            bins=col([t.bins for t in rows]),
            visit_numbers=tuple(number[t.session_id] for t in rows),
            left_out=left_out,
        )

    def _trial_row(self, db: Session, t: Trial) -> TrialRow:
        summary = t.summary or {}
        duration = walking_time_s(t, self.rate_hz)
        adaptation = summary.get("adaptation") if isinstance(summary, dict) else None
        updates = adaptation.get("updates") if isinstance(adaptation, dict) else None
        phase = summary.get("phase_vs_truth") if isinstance(summary, dict) else None
        phase_rmse = _num(phase.get("late_rmse_pct")) if isinstance(phase, dict) else None
        rec = crud.recording_for_trial(db=db, trial_id=t.id)
        torque = _num(summary.get("torque_rmse_nm")) if isinstance(summary, dict) else None
        label_torque = None
        if rec is not None and _state(t.state).final:
            measured = self._recorded_torque_rmse(t, rec.path, rec.sha256)
            torque = measured[0] if torque is None else torque
            label_torque = measured[1]
        label_phase = _num(summary.get("label_phase_rmse_pct"))
        if not t.assist:
            torque = label_torque = None  # a transparent trial commands no torque to track
        snap = db.scalars(
            select(Snapshot).where(Snapshot.trial_id == t.id).order_by(Snapshot.id.desc())
        ).first()
        return TrialRow(
            id=t.id,
            session_id=t.session_id,
            task=Task(t.task),
            speed_mps=t.speed_mps,
            incline_deg=t.incline_deg,
            state=_state(t.state),
            started_at=t.started_at.strftime("%Y-%m-%d %H:%M"),
            duration_s=duration,
            updates=updates if isinstance(updates, int) else None,
            phase_rmse_pct=phase_rmse,
            torque_rmse_nm=torque,
            recording_id=rec.id if rec is not None else None,
            fault=t.fault,
            kind=trial_kind(t.assist),
            label_phase_rmse_pct=label_phase,
            torque_label_rmse_nm=label_torque,
            bins=snap.bins_left + snap.bins_right if snap is not None else _pruned_bins(summary),
        )

    def _recorded_torque_rmse(
        self, t: Trial, rel: str, sha: str
    ) -> tuple[float | None, float | None]:
        """Torque RMSE from the MCAP (cached per file content): against the profile at the
        true phase (simulation) and at the heel-strike-labelled phase (every device)."""
        key = (t.id, sha)
        if key not in self._torque_rmse:
            try:
                review = self._review_file(t, self.store.resolve(rel))
            except Exception as exc:  # missing or damaged: History shows "–", once logged
                log.warning("trial %d: no torque tracking from %s (%s)", t.id, rel, exc)
                self._torque_rmse[key] = (math.nan, math.nan)
                return None, None

            def mean(d: dict[str, float]) -> float:
                values = [v for v in d.values() if math.isfinite(v)]
                return float(np.mean(values)) if values else math.nan

            self._torque_rmse[key] = (
                mean(review.torque_rmse_nm),
                mean(review.torque_label_rmse_nm),
            )
        truth, label = self._torque_rmse[key]
        return (truth if math.isfinite(truth) else None, label if math.isfinite(label) else None)

    def visit_report(self, session_id: int) -> report.VisitReport:
        """The visit's report: (PDF bytes, the same as HTML text, the PDF's file name);
        reads only (:mod:`app.clinic.report`). NotFound for a visit that is not there."""
        return report.build(self, session_id, self.config)

    def recording_download(self, trial_id: int) -> tuple[Path, str]:
        """A trial's finished recording and the name it is downloaded under
        (:func:`recording_name`); NotFound while it has none."""
        path = self.recording_file(trial_id)
        with self.sessions() as db:
            trial = crud.get_trial(db=db, trial_id=trial_id)
            sess = crud.get_session(db=db, session_id=trial.session_id)
            code = crud.get_subject(db=db, subject_id=sess.subject_id).code
        return path, recording_name(code, self.visit_number(sess.id), trial_id)

    def recording_file(self, trial_id: int) -> Path:
        """The finished recording of a trial (NotFound while it has none)."""
        with self.sessions() as db:
            crud.get_trial(db=db, trial_id=trial_id)
            rec = crud.recording_for_trial(db=db, trial_id=trial_id)
            if rec is None:
                raise crud.NotFound(f"trial {trial_id} has no recording", field="trial_id")
            return self.store.resolve(rec.path)

    # --- review ---------------------------------------------------------------------
    def review(self, trial_id: int) -> Review:
        """A finished trial's torque tracking, phase and update latency, from its MCAP."""
        with self.sessions() as db:
            trial = crud.get_trial(db=db, trial_id=trial_id)
            if not _state(trial.state).final:
                raise crud.Conflict(
                    f"trial {trial_id} is still running: review it once it has ended",
                    field="trial_id",
                )
            rec = crud.recording_for_trial(db=db, trial_id=trial_id)
            if rec is None:
                raise crud.NotFound(f"trial {trial_id} has no recording", field="trial_id")
            path = self.store.resolve(rec.path)
        try:
            return self._review_file(trial, path)
        except Exception:  # damaged MCAP (mcap raises its own errors), unreadable file
            log.warning("trial %d: recording unreadable", trial_id, exc_info=True)
            raise crud.Conflict(
                f"the recording of trial {trial_id} is damaged and cannot be reviewed; "
                "its exported copy can be checked in Foxglove",
                field="recording",
            ) from None

    def _review_file(self, trial: Trial, path: Path) -> Review:
        topics = read_recording(path)
        cmd = topics.get("/torque/command", [])
        if not cmd:
            raise ValueError("it holds no torque commands")
        t0 = cmd[0][0]

        def series(topic: str, keys: tuple[str, str]) -> tuple[FloatArray, FloatArray, FloatArray]:
            msgs = topics.get(topic, [])
            t = np.asarray([(ns - t0) / 1e9 for ns, _ in msgs], dtype=np.float64)
            a = np.asarray([_num_or_nan(p.get(keys[0])) for _, p in msgs], dtype=np.float64)
            b = np.asarray([_num_or_nan(p.get(keys[1])) for _, p in msgs], dtype=np.float64)
            return t, a, b

        t, cl, cr = series("/torque/command", ("left_nm", "right_nm"))
        tp, pl, pr = series("/phase/estimate", ("left_pct", "right_pct"))
        tt, ql, qr = series("/sim/truth", ("left_phase_pct", "right_phase_pct"))

        def on_t(ts: FloatArray, v: FloatArray) -> FloatArray:
            if len(ts) < 2:
                return np.full(len(t), math.nan)
            return np.asarray(np.interp(t, ts, v, left=math.nan, right=math.nan))

        phase = {"left": on_t(tp, pl), "right": on_t(tp, pr)}
        # Truth is a phase: interpolating across its 100 -> 0 wrap would invent a ramp, so
        # take the nearest earlier sample instead.
        truth: dict[str, FloatArray] = {}
        for side, v in (("left", ql), ("right", qr)):
            if len(tt) == 0:
                truth[side] = np.full(len(t), math.nan)
            else:
                idx = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)
                near = np.abs(tt[idx] - t) <= 0.05
                truth[side] = np.where(near, v[idx], math.nan)
        torque = {"left": cl, "right": cr}
        reference: dict[str, FloatArray] = {}
        rmse: dict[str, float] = {}
        label_rmse: dict[str, float] = {}
        strikes: dict[str, FloatArray] = {}
        events = topics.get("/gait/events", [])
        for side in SIDES:
            ok = np.isfinite(truth[side])
            ref = np.full(len(t), math.nan)
            if self.reference is not None and ok.any():
                ref[ok] = self.reference(trial.task, trial.speed_mps, truth[side][ok])
            reference[side] = ref
            rmse[side] = _rms(torque[side] - ref)
            hs = np.asarray(
                [(ns - t0) / 1e9 for ns, p in events if p.get("side") == side], dtype=np.float64
            )
            strikes[side] = hs
            label = _labels_at(t, hs)
            ok = np.isfinite(label)
            label_rmse[side] = math.nan
            if self.reference is not None and ok.any():
                lref = self.reference(trial.task, trial.speed_mps, label[ok])
                label_rmse[side] = _rms(torque[side][ok] - lref)
        updates = tuple(
            (
                (ns - t0) / 1e9,
                str(p.get("side", "?")),
                _num_or_nan(p.get("latency_ms")),
            )
            for ns, p in topics.get("/adaptation/update", [])
        )
        return Review(
            trial_id=trial.id,
            task=trial.task,
            speed_mps=trial.speed_mps,
            t_s=t,
            torque_nm=torque,
            reference_nm=reference,
            phase_pct=phase,
            truth_pct=truth,
            updates=updates,
            torque_rmse_nm=rmse,
            kind=trial_kind(trial.assist),
            state=_state(trial.state),
            duration_s=walking_time_s(trial, self.rate_hz),
            torque_label_rmse_nm=label_rmse,
            heel_strikes_s=strikes,
        )
