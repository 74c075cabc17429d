"""What the dashboard's buttons do: each one calls the clinic service, nothing else.

No viser here: every action takes plain values and returns plain data or raises
:class:`Refused` with one sentence for the clinician (what happened, what to do). The page
shows that sentence; an unexpected exception becomes a generic sentence and goes to the
server log, never onto the page.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar

from app.clinic import RuntimeUnavailable
from app.clinic.visits import ExportFile, Progress, Review, VisitRow
from app.db import crud
from controller.core.config import ClinicConfig
from controller.core.messages import BinInfo
from controller.core.spec import TrialSpec, TrialSpecError, as_sentence
from controller.core.tasks import TASK_TABLE, parse_task

log = logging.getLogger(__name__)
T = TypeVar("T")


class ClinicService(Protocol):
    """The clinic service as the page uses it (``app.clinic.Clinic``)."""

    def subject_by_code(self, code: str, create: bool = False) -> dict[str, Any]: ...
    def start_session(self, subject_id: int, resume: bool = True) -> dict[str, Any]: ...
    def close_session(self, session_id: int) -> dict[str, Any]: ...
    def export_session(self, session_id: int) -> ExportFile: ...
    def history(self, subject_id: int) -> list[VisitRow]: ...
    def visit_bins(self, session_id: int) -> dict[str, tuple[BinInfo, ...]]: ...
    def progress(self, subject_id: int) -> Progress: ...
    def review(self, trial_id: int) -> Review: ...
    def recording_file(self, trial_id: int) -> Path: ...
    def start_trial(self, session_id: int, spec: TrialSpec, redonned: bool = False) -> int: ...
    def stop_trial(self, trial_id: int) -> None: ...
    def estop(self) -> int | None: ...
    def clear_estop(self) -> None: ...
    def zero(self, session_id: int, redonned: bool = False) -> dict[str, Any]: ...
    def direction_check(
        self, session_id: int, side: str, torque_nm: float = ..., duration_s: float = ...
    ) -> dict[str, Any]: ...


class SupervisorView(Protocol):
    """What the page reads from the supervisor."""

    @property
    def running_trial(self) -> int | None: ...
    @property
    def telemetry(self) -> deque[Any]: ...
    def status(self) -> dict[str, Any]: ...
    def acknowledge_fault(self, fault_id: int) -> object: ...


class Refused(Exception):
    """An action the page refuses or that failed: ``sentence`` is what the page shows."""

    def __init__(self, sentence: str) -> None:
        super().__init__(sentence)
        self.sentence = sentence


def readable(exc: BaseException, doing: str) -> str:
    """One sentence for the page: the refusal's own message, or a generic one."""
    if isinstance(exc, Refused):
        return exc.sentence
    if isinstance(exc, crud.DomainError):
        return as_sentence(exc.message)
    if isinstance(exc, RuntimeUnavailable):
        return as_sentence(str(exc)) + " Check the device and try again."
    return (
        f"Something went wrong while {doing}; nothing else was changed. Try again; if it "
        "happens again, note the time and tell the technical contact (it is in the "
        "server log)."
    )


def attempt(doing: str, action: Callable[[], T]) -> T:
    """Run ``action``; any failure becomes :class:`Refused` with a readable sentence."""
    try:
        return action()
    except Exception as exc:
        if not isinstance(exc, Refused | crud.DomainError | RuntimeUnavailable):
            log.exception("dashboard: %s failed", doing)
        raise Refused(readable(exc, doing)) from exc


def limits_text(limits: ClinicConfig, task_name: str) -> str:
    """The clinic's limits for a task, as the page shows them beside the inputs."""
    task = parse_task(task_name)
    lo, hi = limits.speed_limits(task.value)
    incline = (
        f"incline above 0 and at most {limits.incline_limit_deg:g} deg"
        if TASK_TABLE[task].ramp
        else "incline 0 deg (level ground)"
    )
    return f"Clinic limits for {TASK_TABLE[task].title}: speed {lo:g}–{hi:g} m/s, {incline}."


def check_trial(limits: ClinicConfig, spec: TrialSpec) -> TrialSpec:
    """The trial as the clinic will run it (:meth:`TrialSpec.check`), or Refused with the
    sentence naming the value and its limit."""
    try:
        return spec.check(limits)
    except TrialSpecError as exc:
        raise Refused(exc.sentence) from None


class Actions:
    """The page's actions on one clinic service."""

    def __init__(
        self, clinic: ClinicService, supervisor: SupervisorView, limits: ClinicConfig
    ) -> None:
        self.clinic, self.supervisor, self.limits = clinic, supervisor, limits

    def start_session(self, code: str, fresh: bool) -> tuple[dict[str, Any], dict[str, Any]]:
        def run() -> tuple[dict[str, Any], dict[str, Any]]:
            subject = self.clinic.subject_by_code(code, create=True)
            return subject, self.clinic.start_session(subject["id"], resume=not fresh)

        return attempt("starting the session", run)

    def start_trial(self, session_id: int | None, spec: TrialSpec, redonned: bool = False) -> int:
        if session_id is None:
            raise Refused("Start a session first: enter the subject code and press Start session.")
        ok = check_trial(self.limits, spec)
        return attempt(
            "starting the trial",
            lambda: self.clinic.start_trial(session_id, ok, redonned=redonned),
        )

    def stop_trial(self) -> int:
        trial_id = self.supervisor.running_trial
        if trial_id is None:
            raise Refused("No trial is running, so there is nothing to stop.")
        attempt("stopping the trial", lambda: self.clinic.stop_trial(trial_id))
        return trial_id

    def estop(self) -> int | None:
        return attempt("pressing E-STOP", self.clinic.estop)

    def clear_estop(self) -> None:
        attempt("clearing the E-STOP", self.clinic.clear_estop)

    def zero(self, session_id: int | None, redonned: bool = False) -> dict[str, Any]:
        if session_id is None:
            raise Refused("No visit is open: start a session, then zero with the patient standing.")
        return attempt(
            "zeroing the encoders", lambda: self.clinic.zero(session_id, redonned=redonned)
        )

    def direction_check(self, session_id: int | None, side: str) -> dict[str, Any]:
        if session_id is None:
            raise Refused("No visit is open: start a session before the direction check.")
        return attempt(
            f"checking the {side} motor's direction",
            lambda: self.clinic.direction_check(session_id, side),
        )

    def close_visit(self, session_id: int | None) -> dict[str, Any]:
        if session_id is None:
            raise Refused("No visit is open: start a session first.")
        return attempt("closing the visit", lambda: self.clinic.close_session(session_id))

    def export_visit(self, session_id: int | None) -> tuple[str, bytes]:
        if session_id is None:
            raise Refused("No visit is open: start or resume a session to export it.")

        def run() -> tuple[str, bytes]:
            export = self.clinic.export_session(session_id)
            return export.filename, export.path.read_bytes()

        return attempt("exporting the visit", run)

    def history(self, subject_id: int) -> tuple[list[VisitRow], Progress]:
        return attempt(
            "reading the history",
            lambda: (self.clinic.history(subject_id), self.clinic.progress(subject_id)),
        )

    def visit_bins(self, session_id: int) -> dict[str, tuple[BinInfo, ...]]:
        return attempt(
            "reading the visit's replay buffer", lambda: self.clinic.visit_bins(session_id)
        )

    def review(self, trial_id: int) -> Review:
        return attempt("reading the trial's recording", lambda: self.clinic.review(trial_id))

    def recording(self, trial_id: int) -> tuple[str, bytes]:
        def run() -> tuple[str, bytes]:
            path = self.clinic.recording_file(trial_id)
            return path.name, path.read_bytes()

        return attempt("reading the trial's recording", run)

    def acknowledge_fault(self, fault_id: int) -> None:
        attempt("acknowledging the fault", lambda: self.supervisor.acknowledge_fault(fault_id))
