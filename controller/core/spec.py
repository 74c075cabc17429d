"""What one trial is, as the clinician (or a script) asked for it: one frozen contract.

A :class:`TrialSpec` is built by whoever asks for a trial - the API's per-task body models
(:meth:`app.api.schemas.TrialBody.spec`), the dashboard's Start trial, the CLI's ``hipexo
trial`` - validated once against the clinic's limits (:meth:`TrialSpec.check`, called by
the clinic service for every start), and passed whole through the clinic service, the
supervisor, the runtime and the control loop (:class:`controller.core.messages.TrialPlan`
carries it beside what the runtime adds: the trial's id, the recording's path, the
visit's zero offsets, the resumed heads). The database's trial row, the audit log and the
recording's metadata are written from :meth:`TrialSpec.record`.

Adding a trial option is: a field here (with its check, if it has a limit), its widget on
the page, its CLI flag and a migration for its column.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Final

from controller.core.config import ClinicConfig
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import TASK_TABLE, Task, parse_task


def option(default: Any, doc: str, **schema: Any) -> Any:
    """A trial option: its default, its description, and any JSON-schema limits of the
    API body (``max_length=...``)."""
    return field(default=default, metadata={"doc": doc, "schema": schema})


#: The longest clinician's note a trial keeps (characters).
NOTE_MAX_CHARS: Final = 500


class TrialSpecError(ValueError):
    """A trial the clinic will not run: ``field`` names the value, the message says what is
    accepted, in one sentence a clinician can act on."""

    def __init__(self, field: str, sentence: str) -> None:
        super().__init__(sentence)
        self.field = field
        self.sentence = sentence


@dataclass(frozen=True)
class TrialSpec:
    """One trial as asked for; :meth:`check` is the one place its limits are enforced."""

    task: Task
    speed_mps: float
    incline_deg: float = 0.0
    # The options: each one's ``doc`` is its description in the API's schema (the API's
    # body models are made from these fields, :func:`app.api.schemas.trial_create_models`).
    assist: bool = option(
        True, "false: a transparent trial (estimate and adapt, commanded torque 0)"
    )
    adapt: bool = option(True, "update the estimator's final layer every third heel strike")
    replay: bool = option(
        True,
        "update with the configured replay method ([adaptation] method, e.g. the "
        "paper's manifold_replay or manifold_ridge); false: no_replay, the current "
        "cycles alone",
    )
    heel_strikes: HeelStrikeSource | None = option(
        None,
        "where heel strikes come from for this trial; left out: the configured "
        "[heel_strikes] source",
    )
    assist_gating: bool | None = option(
        None,
        "follow the patient: no torque while they stand, less while the estimate is unsure "
        "(controller/control/assist.py); left out: the configured [assist] enabled",
    )
    note: str = option(
        "",
        "the clinician's free-text note on this trial (kept with it, exported, recorded)",
        max_length=NOTE_MAX_CHARS,
    )

    def __post_init__(self) -> None:
        # Accept the text forms a form or a command line gives (``"LG"``, ``"force_plate"``).
        if not isinstance(self.task, Task):
            try:
                object.__setattr__(self, "task", parse_task(str(self.task)))
            except ValueError as exc:
                raise TrialSpecError("task", as_sentence(str(exc))) from None
        if self.heel_strikes is not None and not isinstance(self.heel_strikes, HeelStrikeSource):
            try:
                source = HeelStrikeSource.parse(str(self.heel_strikes))
            except ValueError as exc:
                raise TrialSpecError("heel_strikes", as_sentence(str(exc))) from None
            object.__setattr__(self, "heel_strikes", source)
        for name in ("speed_mps", "incline_deg"):
            object.__setattr__(self, name, _number(name, getattr(self, name)))
        for name in ("assist", "adapt", "replay"):
            if not isinstance(getattr(self, name), bool):
                value = getattr(self, name)
                raise TrialSpecError(name, f"{name} must be true or false, got {value!r}.")
        if self.assist_gating is not None and not isinstance(self.assist_gating, bool):
            value = self.assist_gating
            raise TrialSpecError(
                "assist_gating", f"assist_gating must be true, false or left out, got {value!r}."
            )
        if not isinstance(self.note, str):
            raise TrialSpecError("note", f"note must be text, got {self.note!r}.")
        object.__setattr__(self, "note", self.note.strip())
        if not self.adapt:
            object.__setattr__(self, "replay", False)  # nothing is replayed without updates

    @property
    def title(self) -> str:
        return TASK_TABLE[self.task].title

    def check(self, limits: ClinicConfig) -> TrialSpec:
        """This trial if the clinic may run it, else :class:`TrialSpecError` naming the value
        and its limit. Never clamps: what runs is what the clinician typed."""
        lo, hi = limits.speed_limits(self.task.value)
        if not (math.isfinite(self.speed_mps) and lo <= self.speed_mps <= hi):
            raise TrialSpecError(
                "speed_mps",
                f"Speed {self.speed_mps:g} m/s is outside the clinic's limit for {self.title} "
                f"({lo:g}–{hi:g} m/s); nothing was started: set a speed in that range.",
            )
        incline, top = self.incline_deg, limits.incline_limit_deg
        if TASK_TABLE[self.task].ramp:
            if not (math.isfinite(incline) and 0 < incline <= top):
                raise TrialSpecError(
                    "incline_deg",
                    f"Incline {incline:g} deg is outside the clinic's limit for {self.title} "
                    f"(above 0, at most {top:g} deg); nothing was started: set the incline.",
                )
        elif incline != 0.0:
            raise TrialSpecError(
                "incline_deg",
                f"Incline {incline:g} deg is outside the clinic's limit for {self.title} (0 deg "
                "on level ground); nothing was started: set it to 0 or choose a ramp task.",
            )
        if len(self.note) > NOTE_MAX_CHARS:
            raise TrialSpecError(
                "note",
                f"The note has {len(self.note)} characters; a trial keeps at most "
                f"{NOTE_MAX_CHARS}: shorten it.",
            )
        return self

    def gated(self, configured: bool) -> bool:
        """Whether this trial's assistance follows the patient: the trial's choice, else
        the configuration's (``[assist] enabled``)."""
        return configured if self.assist_gating is None else self.assist_gating

    def with_source(self, configured: str) -> TrialSpec:
        """The heel-strike source filled in from the configuration when the trial named none
        (what the lab set up holds unless the clinician chose otherwise)."""
        if self.heel_strikes is not None:
            return self
        return replace(self, heel_strikes=HeelStrikeSource.parse(configured))

    @property
    def source(self) -> HeelStrikeSource:
        """The heel-strike source; only for a spec resolved by :meth:`with_source`."""
        if self.heel_strikes is None:
            raise ValueError("the trial's heel-strike source was not resolved")
        return self.heel_strikes

    def record(self) -> dict[str, Any]:
        """The spec as stored (database row, audit log, summary, recording metadata)."""
        out = asdict(self)
        out["task"] = self.task.value
        out["heel_strikes"] = None if self.heel_strikes is None else self.heel_strikes.value
        return out


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TrialSpecError(name, f"{name} must be a number, got {value!r}.")
    return float(value)


def as_sentence(text: str) -> str:
    """``text`` as one sentence for a clinician: capitalised, ending in a full stop."""
    text = text.strip()
    text = text[:1].upper() + text[1:]
    return text if text.endswith((".", "!", "?")) else text + "."
