"""The recording's message types: each topic declared once, as a dataclass.

A trial's MCAP file (:mod:`controller.recording.recorder`) has one JSON-schema channel per topic.
Each topic's message is a dataclass here; from it come both

* the payload the control loop writes (:meth:`Message.payload`), and
* the channel's JSON schema (:func:`json_schema`), which the recorder registers and
  checks every payload against before writing it (:func:`check_payload`).

A field's JSON type follows its annotation (``float``: a number, or ``null`` for a
non-finite value - JSON has no NaN; ``int``, ``bool``, ``str``, ``list[...]``, a nested
message); a field with a default is optional and left out of the payload while it is
``None``. Field metadata (:func:`doc`) carries the description, an ``enum`` or a fixed
list length, an integer's range or named constants. Producers may add fields a schema
does not declare (diagnostics): the schemas allow additional properties.

A message type may take a well-known schema's name (``SCHEMA_NAME``): ``/log`` is
``foxglove.Log``, the schema Foxglove's Log panel reads (fields as in Foxglove's schema
reference, https://docs.foxglove.dev/docs/visualization/message-schemas/log). Recordings
made before it hold ``hipexo.Log`` (``level`` a name, ``message``, ``source``); readers
take both (:func:`log_level_name`).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Self

SIDE_ENUM = ("left", "right")
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
#: foxglove.LogLevel: the number of each level name (0 is UNKNOWN; critical is FATAL).
LOG_LEVEL_NUMBERS: Mapping[str, int] = {name: k + 1 for k, name in enumerate(LOG_LEVELS)}
_FOXGLOVE_LEVELS = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")


def doc(
    description: str,
    *,
    enum: tuple[str, ...] | None = None,
    length: int | None = None,
    optional: bool = False,
    minimum: int | None = None,
    maximum: int | None = None,
    consts: tuple[tuple[str, int], ...] | None = None,
) -> Any:
    """A message field: its description, allowed values, list length, an integer's range,
    named constants ((title, value) pairs); ``optional``: it defaults to None and is left
    out of the payload then."""
    meta = {
        "description": description,
        "enum": enum,
        "length": length,
        "minimum": minimum,
        "maximum": maximum,
        "consts": consts,
    }
    if optional:
        return dataclasses.field(default=None, metadata=meta)
    return dataclasses.field(metadata=meta)


class Message:
    """Base of the recorded message types: ``TOPIC`` names the channel."""

    __slots__ = ()
    TOPIC: ClassVar[str] = ""
    DESCRIPTION: ClassVar[str] = ""
    #: A well-known schema's name (foxglove.Log); default ``hipexo.<class name>``.
    SCHEMA_NAME: ClassVar[str] = ""

    def payload(self) -> dict[str, Any]:
        """The JSON object written (optional fields left out while None). Called by the
        control loop for every message: a few microseconds."""
        out: dict[str, Any] = {}
        for name, optional in _fields_of(type(self)):
            value = getattr(self, name)
            if value is None and optional:
                continue
            if isinstance(value, list) and value and isinstance(value[0], Message):
                value = [v.payload() for v in value]
            elif isinstance(value, Message):
                value = value.payload()
            out[name] = value
        return out

    @classmethod
    def of(cls, values: Mapping[str, Any]) -> Self:
        """The message from a mapping holding its required fields: keys it does not
        declare are left out (declare a field here to record it)."""
        return cls(**{name: values.get(name) for name, _ in _fields_of(cls) if name in values})


_FIELDS: dict[type, tuple[tuple[str, bool], ...]] = {}


def _fields_of(cls: type[Message]) -> tuple[tuple[str, bool], ...]:
    """(name, optional) of each field of ``cls``, computed once."""
    got = _FIELDS.get(cls)
    if got is None:
        got = _FIELDS[cls] = tuple(
            (f.name, f.default is None)
            for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        )
    return got


@dataclass(slots=True)
class HipAngles(Message):
    TOPIC = "/hip/angles"
    DESCRIPTION = "Hip flexion angles read from the encoders this tick."
    left_deg: float = doc("Left hip angle, degrees, flexion positive.")
    right_deg: float = doc("Right hip angle, degrees, flexion positive.")


@dataclass(slots=True)
class GaitEvent(Message):
    TOPIC = "/gait/events"
    DESCRIPTION = "A gait event of one leg."
    side: str = doc("Which leg.", enum=SIDE_ENUM)
    kind: str = doc("Event kind, e.g. heel_strike or toe_off.")
    source: str | None = doc(
        "Where it came from: force-plate, footswitch, kinematic or sim.", optional=True
    )


@dataclass(slots=True)
class PhaseEstimate(Message):
    TOPIC = "/phase/estimate"
    DESCRIPTION = "Gait phase estimated by the controller, 0-100 % from heel strike."
    left_pct: float = doc("Left gait phase, percent.")
    right_pct: float = doc("Right gait phase, percent.")
    left_held: bool | None = doc("Zero-order hold (late).", optional=True)
    right_held: bool | None = doc("Zero-order hold (late).", optional=True)


@dataclass(slots=True)
class TorqueCommand(Message):
    TOPIC = "/torque/command"
    DESCRIPTION = "Torque sent to the motors, after the safety envelope."
    left_nm: float = doc("Left hip torque command, N*m.")
    right_nm: float = doc("Right hip torque command, N*m.")
    left_applied_nm: float | None = doc(
        "Left torque the motor reported applying, N*m (null: no reply).", optional=True
    )
    right_applied_nm: float | None = doc(
        "Right torque the motor reported applying, N*m (null: no reply).", optional=True
    )
    left_requested_nm: float | None = doc(
        "Left torque the assistance profile asked for at the estimated phase, before the "
        "torque guard (limit, slew, fade-in, faults), N*m; 0 in a transparent trial.",
        optional=True,
    )
    right_requested_nm: float | None = doc(
        "Right torque the profile asked for at the estimated phase, before the guard, N*m.",
        optional=True,
    )


@dataclass(slots=True)
class AdaptationUpdate(Message):
    TOPIC = "/adaptation/update"
    DESCRIPTION = "One online update of a side's estimator head."
    side: str = doc("Which leg.", enum=SIDE_ENUM)
    latency_ms: float = doc("End to end, trigger in the loop to weights in use.")
    bins: int = doc("Bins in the gait-manifold replay buffer.")
    replayed: list[str] = doc("Keys of the bins replayed in this update.")
    compute_ms: float | None = doc("Compute time of the update, ms.", optional=True)
    accepted: bool | None = doc("False: non-finite, rejected.", optional=True)
    loss: float | None = doc("Training loss of the update.", optional=True)


@dataclass(slots=True)
class ReplayBin(Message):
    """One bin of a replay buffer (nested in :class:`ReplayBins`, no topic of its own)."""

    key: list[int] = doc("Grid key, floor(latent / grid interval).", length=3)
    latent: list[float] = doc("PC1, PC2, cycle duration.", length=3)
    rmse_pct: float = doc("Current phase RMSE on the bin, percent.")


@dataclass(slots=True)
class ReplayBins(Message):
    TOPIC = "/replay/bins"
    DESCRIPTION = "The replay buffer of one side after an update."
    side: str = doc("Which leg.", enum=SIDE_ENUM)
    bins: list[ReplayBin] = doc("The buffer's bins.")


@dataclass(slots=True)
class LoopStats(Message):
    TOPIC = "/loop/stats"
    DESCRIPTION = "Control-loop timing statistics."
    ticks: int = doc("Ticks since the trial started.")
    missed_deadlines: int = doc("Ticks that ended after their deadline.")
    period_ms: float | None = doc("Measured tick period, ms.")
    compute_ms: float | None = doc("Compute time of the tick, ms.")
    jitter_p99_ms: float | None = doc("99th percentile of the period's jitter, ms.", optional=True)
    updates: int | None = doc("Online updates applied so far.", optional=True)
    recorder_dropped: int | None = doc("Messages the recorder dropped so far.", optional=True)
    stale_updates: int | None = doc(
        "Online updates dropped so far, older than [adaptation] max_update_age_s.", optional=True
    )


@dataclass(slots=True)
class Time(Message):
    """A time as Foxglove's schemas write it (nested in :class:`Log`, no topic of its own)."""

    sec: int = doc("Seconds since the Unix epoch.", minimum=0)
    nsec: int = doc("Nanoseconds within the second.", minimum=0, maximum=999_999_999)


@dataclass(slots=True)
class Log(Message):
    TOPIC = "/log"
    SCHEMA_NAME = "foxglove.Log"
    DESCRIPTION = (
        "A log line worth keeping with the trial (faults, state changes), in the schema "
        "Foxglove's Log panel reads."
    )
    timestamp: Time = doc("When it was logged.")
    level: int = doc(
        "Severity (foxglove.LogLevel).",
        consts=tuple((title, k) for k, title in enumerate(_FOXGLOVE_LEVELS)),
    )
    message: str = doc("Human-readable text.")
    name: str = doc("Component that logged it.")
    file: str = doc("Source file (empty: not recorded).")
    line: int = doc("Line in the source file (0: not recorded).", minimum=0)

    @classmethod
    def entry(cls, level: str, message: str, t_ns: int, name: str = "hipexo") -> Log:
        """A log line of level ``level`` (a name of :data:`LOG_LEVELS`) at ``t_ns``
        (Unix-epoch ns, the recording's log time)."""
        return cls(
            Time(t_ns // 1_000_000_000, t_ns % 1_000_000_000),
            LOG_LEVEL_NUMBERS.get(level, 0),
            message,
            name,
            "",
            0,
        )


def upgrade_log(payload: Mapping[str, Any], t_ns: int) -> Mapping[str, Any]:
    """A ``/log`` payload given the short way (``level`` a name, ``message``, optional
    ``source``) as foxglove.Log at ``t_ns``; any other payload as it is (then checked)."""
    level = payload.get("level")
    if not isinstance(level, str) or level not in LOG_LEVEL_NUMBERS or "timestamp" in payload:
        return payload
    message = payload.get("message")
    name = payload.get("source") or "hipexo"
    if not isinstance(message, str) or not isinstance(name, str):
        return payload
    return Log.entry(level, message, t_ns, name).payload()


def log_level_name(payload: Mapping[str, Any]) -> str:
    """The level name of a recorded ``/log`` message: foxglove.Log's number, or the name
    recordings before it held."""
    level = payload.get("level")
    if isinstance(level, str):
        return level
    if isinstance(level, int) and 1 <= level <= len(LOG_LEVELS):
        return LOG_LEVELS[level - 1]
    return "unknown"


@dataclass(slots=True)
class SimTruth(Message):
    TOPIC = "/sim/truth"
    DESCRIPTION = "Simulator ground truth (simulation only)."
    left_phase_pct: float = doc("True left gait phase, percent.")
    right_phase_pct: float = doc("True right gait phase, percent.")
    left_reference_nm: float | None = doc(
        "Left reference torque: the assistance profile at the true phase, N*m (what a "
        "perfect phase estimate would ask for; 0 in a transparent trial).",
        optional=True,
    )
    right_reference_nm: float | None = doc(
        "Right reference torque: the profile at the true phase, N*m.", optional=True
    )


ASSIST_STATES = (
    "assisting",
    "held: patient standing",
    "held: no steps",
    "held: waiting for confident strides",
    "reduced: estimate unsure",
    "gating off",
)


@dataclass(slots=True)
class AssistState(Message):
    TOPIC = "/assist/state"
    DESCRIPTION = (
        "Whether the patient walks, how far the estimate can be trusted, and the assist "
        "scale in force, per side (controller/control/assist.py)."
    )
    left_walking: bool = doc("Left: the patient walks (hips move, steps come).")
    right_walking: bool = doc("Right: the patient walks.")
    left_confidence: float = doc("Left estimate's confidence, 0..1.")
    right_confidence: float = doc("Right estimate's confidence, 0..1.")
    left_scale: float = doc("Left assist scale in force (after the fade), 0..1.")
    right_scale: float = doc("Right assist scale in force, 0..1.")
    left_state: str = doc("Left, in words.", enum=ASSIST_STATES)
    right_state: str = doc("Right, in words.", enum=ASSIST_STATES)


@dataclass(slots=True)
class TrialSpeed(Message):
    TOPIC = "/trial/speed"
    DESCRIPTION = "The belt speed the assistance profile scales with, when it changes."
    speed_mps: float = doc("Speed, m/s.")
    source: str = doc("Who set it: start, or a change asked for during the trial.")


#: Every recorded message type, in channel order.
MESSAGES: tuple[type[Message], ...] = (
    HipAngles,
    GaitEvent,
    PhaseEstimate,
    TorqueCommand,
    AdaptationUpdate,
    ReplayBins,
    LoopStats,
    Log,
    SimTruth,
    AssistState,
    TrialSpeed,
)


# --------------------------------------------------------------------------- schemas


def _type_schema(tp: Any, meta: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON schema of one annotation (None stripped: optional is a default's)."""
    args = typing.get_args(tp)
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        (tp,) = [a for a in args if a is not type(None)]
        args = typing.get_args(tp)
    if typing.get_origin(tp) is list:
        out: dict[str, Any] = {"type": "array", "items": _type_schema(args[0], {})}
        if meta.get("length") is not None:
            out["minItems"] = out["maxItems"] = meta["length"]
        return out
    if isinstance(tp, type) and issubclass(tp, Message):
        return _object_schema(tp)
    if meta.get("consts") is not None:
        return {"oneOf": [{"title": title, "const": value} for title, value in meta["consts"]]}
    names = {float: ["number", "null"], int: "integer", bool: "boolean", str: "string"}
    out = {"type": names[tp]}
    if meta.get("enum") is not None:
        out["enum"] = list(meta["enum"])
    for bound in ("minimum", "maximum"):
        if meta.get(bound) is not None:
            out[bound] = meta[bound]
    return out


def _object_schema(cls: type[Message]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required: list[str] = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        props[f.name] = _type_schema(hints[f.name], f.metadata)
        if f.metadata.get("description"):
            props[f.name]["description"] = f.metadata["description"]
        if f.default is dataclasses.MISSING:
            required.append(f.name)
    # Producers may add fields (e.g. diagnostics) without a schema change.
    return {
        "type": "object",
        "properties": props,
        "required": required,
        "additionalProperties": True,
    }


_SCHEMAS: dict[str, dict[str, Any]] = {}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """The channel's JSON schema (draft 2020-12) of message type ``cls`` (computed once;
    not to be modified)."""
    name = schema_name(cls)
    if name not in _SCHEMAS:
        _SCHEMAS[name] = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": name,
            "description": cls.DESCRIPTION,
            **_object_schema(cls),
        }
    return _SCHEMAS[name]


def schema_name(cls: type[Message]) -> str:
    return cls.SCHEMA_NAME or f"hipexo.{cls.__name__}"


# --------------------------------------------------------------------------- checking


def _check(value: Any, schema: Mapping[str, Any], where: str) -> str | None:
    """Why ``value`` (JSON types) does not fit ``schema`` (the subset above), or None."""
    if "oneOf" in schema:
        allowed = [c["const"] for c in schema["oneOf"]]
        good = isinstance(value, int) and not isinstance(value, bool) and value in allowed
        return None if good else f"{where} = {value!r} is not one of {allowed}"
    kind = schema.get("type")
    if kind == "object":
        if not isinstance(value, Mapping):
            return f"{where} is not an object"
        missing = [k for k in schema["required"] if k not in value]
        if missing:
            return f"{where} lacks {missing}"
        for key, sub in schema["properties"].items():
            if key in value:
                why = _check(value[key], sub, f"{where}.{key}")
                if why:
                    return why
        return None
    if kind == "array":
        if not isinstance(value, list | tuple):
            return f"{where} is not an array"
        n = schema.get("minItems")
        if n is not None and len(value) != n:
            return f"{where} has {len(value)} items, not {n}"
        for k, item in enumerate(value):
            why = _check(item, schema["items"], f"{where}[{k}]")
            if why:
                return why
        return None
    ok = {
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "boolean": lambda v: isinstance(v, bool),
        "string": lambda v: isinstance(v, str),
    }
    if isinstance(kind, list):  # a number or null
        good = value is None or (
            isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        )
    else:
        good = ok[str(kind)](value)
    if not good:
        return f"{where} = {value!r} is not {kind}"
    if "enum" in schema and value not in schema["enum"]:
        return f"{where} = {value!r} is not one of {schema['enum']}"
    if "minimum" in schema and value < schema["minimum"]:
        return f"{where} = {value!r} is below {schema['minimum']}"
    if "maximum" in schema and value > schema["maximum"]:
        return f"{where} = {value!r} is above {schema['maximum']}"
    return None


def check_payload(cls: type[Message], payload: Any) -> str | None:
    """Why ``payload`` (already JSON types) does not fit ``cls``'s schema, or None."""
    return _check(payload, json_schema(cls), schema_name(cls))
