"""Sessions (visits): start (resuming the replay buffer), read, close, export, report.

Each route calls the clinic service (:mod:`app.clinic`), the same code the dashboard uses.
"""

from __future__ import annotations

from fastapi import APIRouter, status
from fastapi.responses import FileResponse, HTMLResponse, Response

from app.api.deps import OperatorDep, SessionDep, StateDep
from app.api.routes.trials import trial_public
from app.api.schemas import AUTH_ERRORS, BODY_ERRORS, SessionCreate, SessionPublic, responses
from app.clinic.report import VisitReport
from app.db import crud

router = APIRouter(prefix="/api", tags=["sessions"], dependencies=[OperatorDep])


@router.post(
    "/subjects/{subject_id}/sessions",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionPublic,
    responses=responses(*BODY_ERRORS, 404),
)
def start_session(
    subject_id: int, state: StateDep, body: SessionCreate | None = None
) -> SessionPublic:
    started = state.clinic.start_session(subject_id, (body or SessionCreate()).resume)
    return SessionPublic.model_validate(started)


@router.get(
    "/sessions/{session_id}", response_model=SessionPublic, responses=responses(*AUTH_ERRORS, 404)
)
def get_session(session_id: int, db: SessionDep, state: StateDep) -> SessionPublic:
    sess = SessionPublic.model_validate(crud.get_session(db=db, session_id=session_id))
    return sess.model_copy(update={"number": state.clinic.visit_number(session_id)})


@router.post(
    "/sessions/{session_id}/close",
    response_model=SessionPublic,
    responses=responses(*AUTH_ERRORS, 404, 409),
)
def close_session(session_id: int, state: StateDep) -> SessionPublic:
    return SessionPublic.model_validate(state.clinic.close_session(session_id))


@router.get(
    "/sessions/{session_id}/export",
    response_class=FileResponse,
    responses={
        200: {
            "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
            "description": "the visit's MCAP recordings, session.json and a Foxglove layout",
        },
        **responses(*AUTH_ERRORS, 404, 409),
    },
)
def export_session(session_id: int, state: StateDep) -> FileResponse:
    export = state.clinic.export_session(
        session_id, lambda db, t: trial_public(db, t).model_dump(mode="json")
    )
    return FileResponse(export.path, media_type="application/zip", filename=export.filename)


def _report(state: StateDep, db: SessionDep, session_id: int, form: str) -> VisitReport:
    made = state.clinic.visit_report(session_id)
    sess = crud.get_session(db=db, session_id=session_id)
    crud.audit(
        db=db,
        action="visit_report",
        subject_id=sess.subject_id,
        session_id=session_id,
        detail={"format": form},
    )
    db.commit()
    return made


@router.get(
    "/sessions/{session_id}/report.pdf",
    response_class=Response,
    responses={
        200: {
            "content": {"application/pdf": {"schema": {"type": "string", "format": "binary"}}},
            "description": "the visit report (an open or a closed visit), to sign and file",
        },
        **responses(*AUTH_ERRORS, 404),
    },
)
def visit_report_pdf(session_id: int, state: StateDep, db: SessionDep) -> Response:
    made = _report(state, db, session_id, "pdf")
    return Response(
        made.pdf,
        media_type="application/pdf",
        headers={"Content-Disposition": f'attachment; filename="{made.filename}"'},
    )


@router.get(
    "/sessions/{session_id}/report.html",
    response_class=Response,
    responses={
        200: {
            "content": {"text/html": {"schema": {"type": "string"}}},
            "description": "the visit report as HTML, the same text as the PDF",
        },
        **responses(*AUTH_ERRORS, 404),
    },
)
def visit_report_html(session_id: int, state: StateDep, db: SessionDep) -> HTMLResponse:
    made = _report(state, db, session_id, "html")
    return HTMLResponse(
        made.html,
        headers={"Content-Disposition": f'inline; filename="{made.html_filename}"'},
    )
