"""Clinic actions shared by the HTTP API and the dashboard: one implementation of each.

Each function opens its own database transaction, does one clinical action and returns
plain data, raising :mod:`app.db.crud` errors (NotFound, Conflict, InvalidInput) or
:class:`RuntimeUnavailable` when the runtime cannot start. The API maps them to status
codes; the dashboard shows their messages.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.clinic.audit_aside import AsideAudits
from app.clinic.outcomes import DatabaseUnavailable, OutcomeStore
from app.clinic.recordings import InsufficientStorage, RecordingStore
from app.clinic.visits import TorqueReference, Visits
from app.db import crud
from app.db.models import Trial
from app.supervisor import EStopLatched, NotRunning, RuntimeBusy, StartFailed, Supervisor
from controller.control.safety import torque_limit_nm
from controller.core.messages import TrialState
from controller.core.spec import TrialSpec, TrialSpecError
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.hardware.bringup import MAX_CHECK_DURATION_S, MIN_CHECK_DURATION_S

__all__ = ["Clinic", "DatabaseUnavailable", "InsufficientStorage", "RuntimeUnavailable"]


class RuntimeUnavailable(RuntimeError):
    """The runtime processes could not be started."""


class Clinic(Visits):
    """The clinic service: the visit side (:class:`Visits`) and the trial side below."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        supervisor: Supervisor,
        store: RecordingStore | None = None,
        exports_dir: Path | None = None,
        reference: TorqueReference | None = None,
        outcomes: OutcomeStore | None = None,
    ) -> None:
        store = store or RecordingStore(supervisor.recordings_dir)
        super().__init__(
            sessions,
            store,
            running_trial=lambda: supervisor.running_trial,
            exports_dir=exports_dir or store.root.parent / "exports",
            reference=reference,
            config=supervisor.cfg,
        )
        self.supervisor = supervisor
        self.outcomes = outcomes or OutcomeStore(sessions, store)
        #: Stop's and E-STOP's audit rows: filed at once, stored when the database allows.
        self.audits = AsideAudits(sessions, store.root)

    def _check_storage(self) -> None:
        """Refuse a start the database or the disk cannot take: 503 while an earlier
        trial's outcome is still waiting for the database, 507 without room to record."""
        still = self.outcomes.apply_pending()
        if still:
            why = self.outcomes.pending_reason(still[0]) or "it refuses writes"
            raise DatabaseUnavailable(
                f"the database cannot be written ({why}): the outcome of trial "
                f"{', '.join(map(str, still))} is kept in its outcome file beside the "
                "recording and is stored as soon as the database accepts it; start the "
                "next trial then"
            )
        sup = self.supervisor
        self.store.check_space(sup.cfg.storage, sup.cfg.clinic.max_trial_s)

    # --- trials ---------------------------------------------------------------------
    def start_trial(self, session_id: int, spec: TrialSpec, redonned: bool = False) -> int:
        """Start ``spec`` in a visit; returns the trial's id once its 100 Hz loop has ticked.

        The spec is checked against the clinic's limits here, once, for every caller (API,
        page, scripts); a spec without a heel-strike source gets the configured
        ``[heel_strikes] source`` (what the lab set up holds unless the clinician chose
        otherwise for this trial).
        ``redonned``: the cuffs were put on again since the last trial, so the visit's
        zero is stale - refused (Conflict) unless Zero was done after the last trial.
        Kinematic heel strikes use the subject's stored calibration of this task, from
        any visit (:meth:`calibrate_heel_strikes`), when there is one.

        The runtime is claimed *before* the trial's row is written, so of two starts at
        the same moment one gets the trial and the other a Conflict, and no half-started
        trial is ever left behind. An E-STOP pressed while this runs wins: the trial
        never enables the motors and ends ``aborted``.
        """
        requested = time.monotonic()
        try:
            spec = spec.check(self.supervisor.cfg.clinic)
        except TrialSpecError as exc:
            raise crud.InvalidInput(exc.sentence, field=exc.field) from None
        spec = spec.with_source(self.supervisor.cfg.heel_strikes.source)
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            if sess.closed_at is not None:
                raise crud.Conflict(f"session {sess.id} is closed", field="session_id")
            if redonned and not self._zeroed_since_last_trial(sess):
                raise crud.Conflict(
                    "the cuff was re-donned: zero again with the patient standing (Zero, "
                    "with 'cuff re-donned' ticked) before starting this trial",
                    field="redonned",
                )
        self._check_storage()
        try:
            self.supervisor.reserve()
        except (EStopLatched, RuntimeBusy) as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        except StartFailed as exc:
            raise RuntimeUnavailable(str(exc)) from None
        try:
            with self.sessions() as db:
                sess = crud.get_session(db=db, session_id=session_id)
                subject = crud.get_subject(db=db, subject_id=sess.subject_id)
                snapshots = self._snapshots_for(db, session_id)
                zero = (sess.zero_left_deg or 0.0, sess.zero_right_deg or 0.0)
                donning = crud.donning_id(sess)
                calibration = self._calibration_for(db, sess.subject_id, spec)
                trial = crud.create_trial(db=db, session_id=session_id, spec=spec)
                crud.audit(
                    db=db,
                    action="trial_start",
                    subject_id=subject.id,
                    session_id=session_id,
                    trial_id=trial.id,
                    detail=spec.record(),
                )
                db.commit()
                trial_id, code = trial.id, subject.code
        except BaseException:
            self.supervisor.release()
            raise
        try:
            self.supervisor.start_trial(
                trial_id,
                code,
                session_id,
                spec,
                snapshots,
                zero_offsets_deg=zero,
                requested_at=requested,
                donning=donning,
                heel_strike_calibration=calibration,
            )
        except (StartFailed, RuntimeBusy) as exc:
            with self.sessions() as db:
                # The runtime may have stored the failure itself (a fault the controller
                # reported): then the row is final already.
                if crud.get_trial(db=db, trial_id=trial_id).state == TrialState.RUNNING:
                    crud.finish_trial(
                        db=db,
                        trial_id=trial_id,
                        state=TrialState.FAULTED,
                        summary={"start": {"error": str(exc)}},
                        fault=f"did not start: {exc}",
                    )
                    db.commit()
            raise RuntimeUnavailable(f"the trial could not start: {exc}") from None
        return trial_id

    @staticmethod
    def _zeroed_since_last_trial(sess: Any) -> bool:
        if sess.zeroed_at is None:
            return False
        last = sess.trials[-1].started_at if sess.trials else None
        return last is None or sess.zeroed_at > last

    @staticmethod
    def _calibration_for(
        db: Session, subject_id: int, spec: TrialSpec
    ) -> tuple[float, float] | None:
        from controller.control.gait_events import task_key

        if spec.heel_strikes is not HeelStrikeSource.KINEMATIC:
            return None
        key = task_key(spec.task.value, spec.speed_mps, spec.incline_deg)
        row = crud.latest_heel_strike_calibration(db=db, subject_id=subject_id, task=key)
        return None if row is None else (row.left_offset_fraction, row.right_offset_fraction)

    def calibrate_heel_strikes(self, trial_id: int) -> dict[str, Any]:
        """Store the subject's kinematic heel-strike calibration for the trial's task,
        fitted on a finished footswitch trial (its recorded hip angles against its
        footswitch heel strikes); later kinematic trials of that task use it."""
        from controller.control.gait_events import calibrate_from_recording, task_key

        with self.sessions() as db:
            trial = crud.get_trial(db=db, trial_id=trial_id)
            if trial.state == TrialState.RUNNING:
                raise crud.Conflict(f"trial {trial_id} is still running", field="trial")
            if trial.heel_strikes != HeelStrikeSource.FOOTSWITCH:
                raise crud.Conflict(
                    f"trial {trial_id} took its heel strikes from {trial.heel_strikes}; a "
                    "calibration needs a footswitch walk",
                    field="trial",
                )
            rec = crud.recording_for_trial(db=db, trial_id=trial_id)
            if rec is None:
                raise crud.NotFound(f"trial {trial_id} has no recording", field="trial")
            path = self.store.resolve(rec.path)
            sess = crud.get_session(db=db, session_id=trial.session_id)
            key = task_key(trial.task, trial.speed_mps, trial.incline_deg)
        try:
            offsets, strikes = calibrate_from_recording(path)
        except ValueError as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        with self.sessions() as db:
            row = crud.store_heel_strike_calibration(
                db=db,
                subject_id=sess.subject_id,
                session_id=sess.id,
                task=key,
                offset_fraction=offsets,
                strikes=strikes,
            )
            crud.audit(
                db=db,
                action="hs_calibration",
                subject_id=sess.subject_id,
                session_id=sess.id,
                trial_id=trial_id,
                detail={"task": key, "left": offsets[0], "right": offsets[1]},
            )
            db.commit()
            return {
                "subject_id": row.subject_id,
                "task": row.task,
                "left_offset_fraction": row.left_offset_fraction,
                "right_offset_fraction": row.right_offset_fraction,
                "strikes": row.strikes,
            }

    @staticmethod
    def _snapshots_for(db: Session, session_id: int) -> list[bytes] | None:
        """The replay state a new trial starts from: this visit's latest snapshot, else the
        one the visit resumed from (none for a fresh start)."""
        sess = crud.get_session(db=db, session_id=session_id)
        latest = crud.latest_snapshot(db=db, subject_id=sess.subject_id)
        if latest is None:
            return None
        if latest.session_id == sess.id or latest.id == sess.restored_snapshot_id:
            return crud.snapshot_blobs(latest)
        return None

    def stop_trial(self, trial_id: int) -> None:
        """Fade to zero and end the trial. Its outcome may not be in the database yet
        (locked, full): ``outcomes.pending_reason(trial_id)`` then says why; it is kept in
        its sidecar and stored as soon as the database accepts it."""
        with self.sessions() as db:
            trial: Trial = crud.get_trial(db=db, trial_id=trial_id)
            if trial.state != TrialState.RUNNING or self.supervisor.running_trial != trial_id:
                raise crud.Conflict(
                    f"trial {trial_id} is not running ({trial.state})", field="trial"
                )
        try:
            self.supervisor.stop_trial()
        except NotRunning as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        # Who asked; the outcome itself is stored by the runtime's callback (the server's).
        self._audit_aside("stop_request", trial_id)

    def set_speed(self, trial_id: int, speed_mps: float) -> dict[str, Any]:
        """Change the speed the running trial's assistance scales with (the belt was set
        to it), within the clinic's limits for the trial's task, never clamped; audited.
        The trial's row keeps the speed it started at; the recording and the summary keep
        every change with its time."""
        with self.sessions() as db:
            trial: Trial = crud.get_trial(db=db, trial_id=trial_id)
            if trial.state != TrialState.RUNNING or self.supervisor.running_trial != trial_id:
                raise crud.Conflict(
                    f"trial {trial_id} is not running ({trial.state}); the speed of a running "
                    "trial can be changed",
                    field="trial",
                )
            spec = TrialSpec(Task(trial.task), speed_mps, trial.incline_deg)
        try:
            spec.check(self.supervisor.cfg.clinic)
        except TrialSpecError as exc:
            raise crud.InvalidInput(
                exc.sentence.replace("nothing was started", "the speed was not changed"),
                field=exc.field,
            ) from None
        try:
            self.supervisor.set_speed(spec.speed_mps)
        except NotRunning as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        with self.sessions() as db:
            crud.audit(
                db=db,
                action="speed_change",
                trial_id=trial_id,
                detail={"trial": trial_id, "speed_mps": spec.speed_mps},
            )
            db.commit()
        return {"trial": trial_id, "speed_mps": spec.speed_mps}

    def sim_patient(self, action: str) -> dict[str, Any]:
        """Simulation only: make the simulated patient of the running trial stop, walk on
        or trip now (a demonstration, a test); audited."""
        if self.supervisor.cfg.device != "sim":
            raise crud.Conflict(
                'the patient is real (device = "can"); this acts on the simulated patient only',
                field="action",
            )
        trial_id = self.supervisor.running_trial
        if trial_id is None or not self.supervisor.patient(action):
            raise crud.Conflict("no trial is running on the simulated exoskeleton", field="trial")
        with self.sessions() as db:
            crud.audit(db=db, action="sim_patient", trial_id=trial_id, detail={"action": action})
            db.commit()
        return {"trial": trial_id, "action": action}

    def estop(self) -> int | None:
        """Zero torque now and latch; the trial (if any) ends ``aborted``. Returns its id.

        Answers at once: it waits for no lock and no process (the trial's row is written
        by the runtime's callback when the controller has ended it).
        """
        trial_id = self.supervisor.estop()
        self._audit_aside("estop", trial_id)
        return trial_id

    def _audit_aside(self, action: str, trial_id: int | None) -> None:
        """Audit a safety action without waiting for the database (Stop and E-STOP wait
        for none): filed durably now, naming who acted, and stored by
        :class:`~app.clinic.audit_aside.AsideAudits` as soon as the database takes it (a
        lock across a Stop lost the row before)."""
        self.audits.add(action, trial_id)

    def clear_estop(self) -> None:
        try:
            self.supervisor.clear_estop()
        except RuntimeBusy as exc:
            raise crud.Conflict(str(exc), field="estop") from None
        with self.sessions() as db:
            crud.audit(db=db, action="estop_clear")
            db.commit()

    def zero(self, session_id: int, redonned: bool = False) -> dict[str, Any]:
        """Zero the encoders at donning, patient standing: stored with the visit.

        ``redonned``: the cuffs were put on again, a new donning of the visit is counted
        first (the simulated device then has that donning's cuff offset). Refused while a
        trial runs (the patient must stand still).
        """
        if self.supervisor.running_trial is not None:
            raise crud.Conflict("a trial is running; stop it before zeroing", field="trial")
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            if redonned:
                sess = crud.redon_session(db=db, session_id=session_id)
                db.commit()
            code = crud.get_subject(db=db, subject_id=sess.subject_id).code
            donning = crud.donning_id(sess)
        try:
            standing = self.supervisor.read_standing(code, donning=donning)
        except (EStopLatched, RuntimeBusy) as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        except StartFailed as exc:
            raise RuntimeUnavailable(str(exc)) from None
        with self.sessions() as db:
            sess = crud.set_session_zero(
                db=db, session_id=session_id, left_deg=standing[0], right_deg=standing[1]
            )
            crud.audit(
                db=db,
                action="zero",
                subject_id=sess.subject_id,
                session_id=session_id,
                detail={"left_deg": standing[0], "right_deg": standing[1]},
            )
            db.commit()
            return {
                "session_id": session_id,
                "left_deg": sess.zero_left_deg,
                "right_deg": sess.zero_right_deg,
                "zeroed_at": sess.zeroed_at,
                "donning": sess.donning,
            }

    def direction_check(
        self, session_id: int, side: str, torque_nm: float = 1.5, duration_s: float = 0.4
    ) -> dict[str, Any]:
        """A small, slow, time-limited torque pulse on one hip (<= 2 N·m, <= 0.5 s); the
        measured motion's sign against the configured direction. Refused during a trial."""
        if side not in ("left", "right"):
            raise crud.InvalidInput(f"must be left or right, got {side!r}", field="side")
        if not 0 < abs(torque_nm) <= 2.0:
            raise crud.InvalidInput(
                f"must be non-zero and at most 2 N·m in size, got {torque_nm}", field="torque_nm"
            )
        if not MIN_CHECK_DURATION_S <= duration_s <= MAX_CHECK_DURATION_S:
            raise crud.InvalidInput(
                f"must be in [{MIN_CHECK_DURATION_S}, {MAX_CHECK_DURATION_S}] s (ten ticks at "
                f"least: a shorter pulse cannot move the hip), got {duration_s}",
                field="duration_s",
            )
        limit = torque_limit_nm(self.supervisor.cfg)
        if abs(torque_nm) > limit:
            raise crud.InvalidInput(
                f"must be at most the torque limit {limit} N·m in size (the lower of [clinic] "
                f"and [control] torque_limit_nm), got {torque_nm}",
                field="torque_nm",
            )
        if self.supervisor.running_trial is not None:
            raise crud.Conflict(
                "a trial is running; stop it before the direction check", field="trial"
            )
        with self.sessions() as db:
            sess = crud.get_session(db=db, session_id=session_id)
            code = crud.get_subject(db=db, subject_id=sess.subject_id).code
        try:
            result = self.supervisor.direction_check(code, side, torque_nm, duration_s)
        except (EStopLatched, RuntimeBusy) as exc:
            raise crud.Conflict(str(exc), field="trial") from None
        except StartFailed as exc:
            raise RuntimeUnavailable(str(exc)) from None
        with self.sessions() as db:
            crud.audit(
                db=db,
                action="direction_check",
                subject_id=sess.subject_id,
                session_id=session_id,
                detail={k: v for k, v in result.items() if k != "detail"},
            )
            db.commit()
        return result
