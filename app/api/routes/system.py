"""Health, status and recording downloads."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse

from app.api.deps import OperatorDep, SessionDep, StateDep
from app.api.schemas import AUTH_ERRORS, responses
from app.db import crud

public = APIRouter(prefix="/api", tags=["system"])
router = APIRouter(prefix="/api", tags=["system"], dependencies=[OperatorDep])


@public.get("/health")
def health() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/status")
def status_(state: StateDep) -> dict[str, Any]:
    return state.supervisor.status()


@router.get(
    "/recordings/{recording_id}/download",
    response_class=FileResponse,
    responses={
        200: {
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
            "description": "the trial's MCAP recording",
        },
        **responses(*AUTH_ERRORS, 404),
    },
)
def download(recording_id: int, db: SessionDep, state: StateDep) -> FileResponse:
    rec = crud.get_recording(db=db, recording_id=recording_id)
    trial = crud.get_trial(db=db, trial_id=rec.trial_id)
    # Only files inside the recordings folder are ever served, named for the clinic
    # (subject code, visit, trial: HEMI-007_visit02_trial04.mcap).
    path, name = state.clinic.recording_download(trial.id)
    crud.audit(db=db, action="download", trial_id=trial.id, session_id=trial.session_id)
    db.commit()
    return FileResponse(path, media_type="application/octet-stream", filename=name)
