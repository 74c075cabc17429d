"""Trials: start, stop, read; the E-STOP and its clearing; zeroing and the direction check.

The router is built from the clinic's configuration (:func:`make_router`), so the trial
body's schema carries the configured per-task limits (one body model per task) and the
OpenAPI contract says exactly what a start accepts.
"""

# No ``from __future__ import annotations``: the trial body type is made at run time
# from the configuration, and FastAPI must see it as an object, not a string.

from typing import Any, Literal

from fastapi import APIRouter, Response, status
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from app.api.deps import OperatorDep, SessionDep, StateDep
from app.api.schemas import (
    AUTH_ERRORS,
    BODY_ERRORS,
    TrialPublic,
    responses,
    trial_create_type,
)
from app.clinic.outcomes import OutcomeStore
from app.db import crud
from app.db.models import Trial
from controller.core.config import ClinicConfig
from controller.core.messages import TrialState
from controller.core.tasks import Task
from controller.hardware.bringup import MAX_CHECK_DURATION_S, MIN_CHECK_DURATION_S


def label_phase_rmse(t: Trial) -> float | None:
    value = (t.summary or {}).get("label_phase_rmse_pct")
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def trial_public(db: Session, t: Trial) -> TrialPublic:
    rec = crud.recording_for_trial(db=db, trial_id=t.id)
    return TrialPublic(
        id=t.id,
        session_id=t.session_id,
        task=Task(t.task),
        speed_mps=t.speed_mps,
        incline_deg=t.incline_deg,
        adapt=t.adapt,
        replay=t.replay,
        heel_strikes=t.heel_strikes,
        assist=t.assist,
        kind="assisted" if t.assist else "transparent",
        label_phase_rmse_pct=label_phase_rmse(t),
        state=TrialState(t.state),
        started_at=t.started_at,
        ended_at=t.ended_at,
        recording_id=rec.id if rec is not None else None,
        summary=t.summary,
        fault=t.fault,
        spec=t.spec,
    )


def trial_or_pending(db: Session, trial_id: int, outcomes: OutcomeStore) -> TrialPublic:
    """The trial as the database holds it; a trial whose outcome waits for the database
    (locked, full) as its sidecar holds it, with ``not_stored`` saying why."""
    t = crud.get_trial(db=db, trial_id=trial_id)
    pub = trial_public(db, t)
    outcome = outcomes.pending().get(trial_id) if t.state == TrialState.RUNNING else None
    if outcome is None:
        return pub
    return pub.model_copy(
        update={
            "state": TrialState(outcome.state),
            "summary": outcome.summary,
            "fault": outcome.fault,
            "not_stored": outcomes.pending_reason(trial_id) or "waiting for the database",
        }
    )


class DirectionCheck(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    side: Literal["left", "right"]
    torque_nm: float = Field(default=1.5, ge=-2.0, le=2.0)
    duration_s: float = Field(
        default=0.4,
        ge=MIN_CHECK_DURATION_S,
        le=MAX_CHECK_DURATION_S,
        description="pulse length: ten ticks at least (a shorter pulse cannot move the hip)",
    )


class SpeedChange(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    speed_mps: float = Field(
        gt=0.0, le=3.0, description="the belt's new speed; within the clinic's limits for the task"
    )


class SpeedAnswer(BaseModel):
    trial: int
    speed_mps: float


class SimPatient(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    action: Literal["stop", "walk", "trip"] = Field(
        description="the simulated patient stops (gait termination), walks on, or trips, now"
    )


class SimPatientAnswer(BaseModel):
    trial: int
    action: str


class EStopAnswer(BaseModel):
    detail: str
    trial: int | None = None
    latched: bool = True


def make_router(clinic: ClinicConfig) -> APIRouter:
    """The trial routes, with a body schema per task at ``clinic``'s limits."""
    router = APIRouter(prefix="/api", tags=["trials"], dependencies=[OperatorDep])
    trial_body: Any = trial_create_type(clinic)

    @router.post(
        "/sessions/{session_id}/trials",
        status_code=status.HTTP_201_CREATED,
        response_model=TrialPublic,
        responses=responses(*BODY_ERRORS, 404, 409, 503, 507),
    )
    def start_trial(
        session_id: int, body: trial_body, db: SessionDep, state: StateDep
    ) -> TrialPublic:
        """Start a trial; answers once its 100 Hz loop ticks. 409: a trial is starting,
        running or stopping, the visit is closed, or the E-STOP is latched. 503: the
        device or runtime could not start it (the reason names what)."""
        trial_id = state.clinic.start_trial(session_id, body.spec(), redonned=body.redonned)
        return trial_public(db, crud.get_trial(db=db, trial_id=trial_id))

    @router.get(
        "/trials/{trial_id}", response_model=TrialPublic, responses=responses(*AUTH_ERRORS, 404)
    )
    def get_trial(trial_id: int, db: SessionDep, state: StateDep) -> TrialPublic:
        return trial_or_pending(db, trial_id, state.clinic.outcomes)

    @router.post(
        "/trials/{trial_id}/stop",
        response_model=TrialPublic,
        responses={
            **responses(*AUTH_ERRORS, 404, 409),
            202: {
                "model": TrialPublic,
                "description": "stopped, but the database cannot be written yet: the "
                "outcome is kept in its sidecar file and stored as soon as it can be "
                "(``not_stored`` says why)",
            },
        },
    )
    def stop_trial(
        trial_id: int, db: SessionDep, state: StateDep, response: Response
    ) -> TrialPublic:
        """Fade torque to zero, finish the recording, store the replay buffer. 200 once
        the outcome is in the database; 202 when it could not be stored yet."""
        state.clinic.stop_trial(trial_id)
        not_stored = state.clinic.outcomes.pending_reason(trial_id)
        db.expire_all()
        pub = trial_or_pending(db, trial_id, state.clinic.outcomes)
        if not_stored is not None or pub.state is TrialState.RUNNING:
            response.status_code = status.HTTP_202_ACCEPTED
            if pub.not_stored is None:
                pub = pub.model_copy(update={"not_stored": not_stored or "not stored yet"})
        return pub

    @router.post(
        "/trials/{trial_id}/speed",
        response_model=SpeedAnswer,
        responses=responses(*BODY_ERRORS, 404, 409),
    )
    def set_speed(trial_id: int, body: SpeedChange, state: StateDep) -> SpeedAnswer:
        """The belt speed changed: the running trial's assistance scales with the new speed
        from its next tick (within the clinic's limits for its task; 422 names the limit,
        nothing changed). Recorded (``/trial/speed``), in the summary and the audit log."""
        return SpeedAnswer(**state.clinic.set_speed(trial_id, body.speed_mps))

    @router.post(
        "/sim/patient",
        response_model=SimPatientAnswer,
        responses=responses(*BODY_ERRORS, 409),
    )
    def sim_patient(body: SimPatient, state: StateDep) -> SimPatientAnswer:
        """Simulation only (``device = "sim"``): the simulated patient of the running trial
        stops, walks on or trips now. 409 on a real exoskeleton or with no trial running."""
        return SimPatientAnswer(**state.clinic.sim_patient(body.action))

    @router.post("/estop", response_model=EStopAnswer, responses=responses(401))
    def estop(state: StateDep) -> EStopAnswer:
        """Zero torque now and latch the E-STOP; answers at once, whatever the runtime
        does (a trial being started or stopped ends aborted)."""
        trial_id = state.clinic.estop()
        if trial_id is None:
            return EStopAnswer(detail="E-STOP latched; no trial was running; torque is zero")
        return EStopAnswer(
            detail=f"E-STOP latched; torque zeroed; trial {trial_id} is being aborted",
            trial=trial_id,
        )

    @router.post("/estop/clear", response_model=EStopAnswer, responses=responses(401, 409))
    def clear_estop(state: StateDep) -> EStopAnswer:
        """Release the E-STOP latch so trials can start again (never resumes a trial)."""
        state.clinic.clear_estop()
        return EStopAnswer(detail="E-STOP cleared; trials can start", latched=False)

    @router.post("/sessions/{session_id}/zero", responses=responses(*AUTH_ERRORS, 404, 409, 503))
    def zero(session_id: int, state: StateDep, redonned: bool = False) -> dict[str, Any]:
        """Zero the encoders at donning (patient standing still): the readings are stored
        with the visit and subtracted in each of its trials. ``?redonned=true``: the cuffs
        were put on again; a new donning is counted before the reading."""
        return state.clinic.zero(session_id, redonned=redonned)

    @router.post(
        "/trials/{trial_id}/heel-strike-calibration",
        responses=responses(*AUTH_ERRORS, 404, 409, 422),
    )
    def calibrate_heel_strikes(trial_id: int, state: StateDep) -> dict[str, Any]:
        """Fit and store the subject's kinematic heel-strike calibration for the trial's
        task from a finished footswitch trial; later kinematic trials of the task use it."""
        return state.clinic.calibrate_heel_strikes(trial_id)

    @router.post(
        "/sessions/{session_id}/direction-check",
        responses=responses(*BODY_ERRORS, 404, 409, 503),
    )
    def direction_check(session_id: int, body: DirectionCheck, state: StateDep) -> dict[str, Any]:
        """A small torque pulse on one hip (<= 2 N·m, <= 0.5 s); motion sign vs config."""
        return state.clinic.direction_check(session_id, body.side, body.torque_nm, body.duration_s)

    return router
