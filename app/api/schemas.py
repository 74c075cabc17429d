"""Request and response bodies, one family per resource (Create / Public)."""

from __future__ import annotations

import dataclasses
import enum
import typing
import unicodedata
from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

from app.clinic.visits import TrialRow
from controller.core.config import ClinicConfig
from controller.core.messages import TrialState
from controller.core.spec import TrialSpec
from controller.core.tasks import TASK_TABLE, Task


class Strict(BaseModel):
    """A request body: unknown keys refused, and no coercion (``0`` is not ``false``)."""

    # allow_inf_nan: JSON's 1e400 parses to inf; every number of a body must be finite.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class SubjectCreate(Strict):
    code: str = Field(
        pattern=r"^[A-Za-z0-9_-]{1,32}$",
        description="pseudonymous code: 1-32 letters, digits, '-' or '_' (never a name)",
    )

    @field_validator("code", mode="before")
    @classmethod
    def _nfkc(cls, value: object) -> object:
        """A full-width or other compatibility form is the code it looks like (Ｐ０１ is
        P01), so that the store compares it with the codes it holds (409, not 422)."""
        return unicodedata.normalize("NFKC", value) if isinstance(value, str) else value


class SubjectPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    code: str
    created_at: datetime


class SessionCreate(Strict):
    resume: bool = True


class SessionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    subject_id: int
    started_at: datetime
    closed_at: datetime | None
    restored_bins: int
    number: int | None = Field(
        default=None, description="the subject's own visit number (1 = the first visit)"
    )
    resumed_open: bool = Field(
        default=False,
        description="true: the subject's visit was still open and is handed back (one open "
        "visit per subject; close it to begin the next)",
    )


class _TrialBodyBase(Strict):
    def spec(self) -> TrialSpec:
        """The trial this body asks for (every field but ``redonned``, which is about the
        visit, not the trial)."""
        values = self.model_dump(exclude={"redonned"})
        return TrialSpec(**values)


def _json_type(tp: Any) -> Any:
    """A spec field's type as a JSON body states it: an enum by its values."""
    args = typing.get_args(tp)
    if args and type(None) in args:
        inner = [a for a in args if a is not type(None)]
        return _json_type(inner[0]) | None
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return Literal.__getitem__(tuple(m.value for m in tp))
    return tp


def _option_fields() -> dict[str, Any]:
    """The trial's options, from :class:`TrialSpec` (its fields with a ``doc``)."""
    hints = typing.get_type_hints(TrialSpec)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(TrialSpec):
        if "doc" not in f.metadata:
            continue
        limits = f.metadata.get("schema", {})
        out[f.name] = (
            _json_type(hints[f.name]),
            Field(default=f.default, description=f.metadata["doc"], **limits),
        )
    return out


#: What every per-task trial body has: the spec's options and ``redonned``.
TrialBody: Any = create_model(
    "TrialBody",
    __base__=_TrialBodyBase,
    __doc__="What every per-task trial body has; ``spec()`` is the trial it asks for.",
    **_option_fields(),
    redonned=(
        bool,
        Field(
            default=False,
            description="the cuff was re-donned since the last trial: refused (409) unless "
            "the visit was zeroed after its last trial",
        ),
    ),
)


def trial_create_models(clinic: ClinicConfig) -> tuple[type[BaseModel], ...]:
    """One trial body per task, its speed and incline limits those of ``[clinic]``.

    In the OpenAPI schema they are a ``oneOf`` discriminated by ``task``, so a schema-valid
    body is always within the clinical limits (no 422 for a body the schema allows).
    """
    models: list[type[BaseModel]] = []
    for task, info in TASK_TABLE.items():
        lo, hi = clinic.speed_limits(task.value)
        speed = (float, Field(ge=lo, le=hi, description=f"treadmill speed, {lo}-{hi} m/s"))
        if info.ramp:
            incline: tuple[Any, Any] = (
                float,
                Field(
                    gt=0,
                    le=clinic.incline_limit_deg,
                    description=f"ramp incline magnitude, (0, {clinic.incline_limit_deg}] deg",
                ),
            )
        else:
            incline = (float, Field(default=0.0, ge=0, le=0, description="0 on level ground"))
        tag: Any = Literal[task.value]
        model = create_model(
            f"TrialCreate{task.value}",
            __base__=TrialBody,
            __doc__=f"A {info.title} ({task.value}) trial.",
            task=(tag, Field(description=info.title)),
            speed_mps=speed,
            incline_deg=incline,
        )
        models.append(model)
    return tuple(models)


def trial_create_type(clinic: ClinicConfig) -> Any:
    """The trial body type for a route: ``Annotated[Union[per-task models], discriminator]``."""
    return Annotated[Union[trial_create_models(clinic)], Field(discriminator="task")]  # noqa: UP007


#: The trial body at the default clinical limits (tests, and routes built at import).
TrialCreate: Any = trial_create_type(ClinicConfig())


class TrialPublic(BaseModel):
    id: int
    session_id: int
    task: Task
    speed_mps: float
    incline_deg: float
    adapt: bool
    replay: bool
    assist: bool = True
    kind: Literal["transparent", "assisted"] = Field(
        default="assisted", description="transparent: no torque commanded (assist false)"
    )
    heel_strikes: str
    spec: dict[str, Any] | None = Field(
        default=None,
        description="the whole trial as it was asked for (every option); null for trials "
        "stored before trials kept it",
    )
    state: TrialState
    label_phase_rmse_pct: float | None = Field(
        default=None,
        description="phase RMSE against the retrospective heel-strike labels the adaptation "
        "trains on, over the trial's last 20 s (%); exists on the real device",
    )
    started_at: datetime
    ended_at: datetime | None
    recording_id: int | None
    summary: dict[str, Any] | None
    fault: str | None
    #: Set while the trial's outcome waits for the database (locked, full): why. The
    #: outcome shown is then its sidecar's; it is stored as soon as the database can be.
    not_stored: str | None = None


class BufferPublic(BaseModel):
    subject_id: int
    bins: int
    per_side: dict[str, int]
    snapshot_id: int | None
    snapshot_at: datetime | None
    format_version: int | None


class Message(BaseModel):
    detail: str


class ValidationProblem(BaseModel):
    """A 422 answer: one readable line naming the fields, and the details per field."""

    detail: str
    errors: list[dict[str, Any]] = []


def response_model(row: type[Any], name: str) -> type[BaseModel]:
    """A response model with a dataclass's fields, in its order and with its types: every
    field required (a response always holds it), described by its metadata's
    ``description``. The dataclass stays the one declaration of the row."""
    hints = typing.get_type_hints(row)
    fields: dict[str, Any] = {
        f.name: (hints[f.name], Field(description=f.metadata.get("description")))
        for f in dataclasses.fields(row)
    }
    model: type[BaseModel] = create_model(name, __doc__=row.__doc__, **fields)
    return model


if TYPE_CHECKING:
    VisitTrial = BaseModel
else:
    VisitTrial = response_model(TrialRow, "VisitTrial")


class BringUpPublic(BaseModel):
    zero_left_deg: float | None
    zero_right_deg: float | None
    zeroed_at: str | None
    direction_checks: list[dict[str, Any]]


class VisitHistory(BaseModel):
    id: int
    number: int = Field(description="the subject's own visit number (1 = the first)")
    started_at: str
    closed_at: str | None
    restored_bins: int
    bringup: BringUpPublic
    trials: list[VisitTrial]


_DESCRIPTIONS = {
    401: "missing or wrong bearer token",
    404: "no such subject, visit, trial or recording",
    409: "refused in the current state (e.g. a trial is running, the visit is closed)",
    413: "request body too large",
    422: "invalid request: the detail names the fields",
    503: "the runtime (device, processes) or the database is unavailable; the detail says why",
    507: "too little free space to record the trial; the detail names the folder and the space",
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these error statuses (every body is ``{"detail": ...}``)."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        model = ValidationProblem if code == 422 else Message
        out[code] = {"model": model, "description": _DESCRIPTIONS[code]}
    return out


#: What every authenticated route can answer besides its success.
AUTH_ERRORS = (401, 422)
#: ... and a route taking a JSON body.
BODY_ERRORS = (401, 413, 422)
