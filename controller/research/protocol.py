"""Evaluation protocols: the paper's personalization / forgetting / testing sequence.

A protocol TOML (``configs/protocols/paper.toml``) names the tasks and durations; this
module turns it into the ordered list of trials each forgetting case runs, and
classifies each forgetting-testing pair the way the paper does ("Main Experiment").
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from controller.core.config import ConfigError
from controller.core.events import EventError, TrialEvent, parse_events
from controller.sim import gait

PAIR_NAMES = (
    "LG, different speed",
    "LG to RA, same speed",
    "LG to RA, different speed",
    "LG to RD, same speed",
    "LG to RD, different speed",
)
#: The paper's per-pair torque RMSE improvements of manifold replay over no replay (%).
PAPER_PAIR_IMPROVEMENT_PCT = (43.0, 27.0, 56.0, 21.0, 48.0)


@dataclass(frozen=True)
class TaskSpec:
    name: str  # e.g. "RA slow"
    task: str  # LG | RA | RD
    speed_name: str
    speed_mps: float
    incline_deg: float


@dataclass(frozen=True)
class TrialSpec:
    phase: str  # personalization | forgetting | testing
    spec: TaskSpec
    duration_s: float  # adaptation part, after the stabilization
    stabilization_s: float

    #: What the patient does in this trial (trial time; the protocol's ``[[events]]``
    #: that fall inside it).
    events: tuple[TrialEvent, ...] = ()

    @property
    def segment(self) -> gait.Segment:
        return gait.Segment(
            self.spec.task,
            self.spec.speed_mps,
            self.stabilization_s + self.duration_s,
            incline_deg=self.spec.incline_deg,
        )


@dataclass(frozen=True)
class Zeroing:
    """``[zeroing]``: the clinic zeroes the encoders with the patient standing at every
    donning and subtracts the reading (controller/control/loop.py). On: every simulated trial (a
    donning) is zeroed before it is walked, with a standing residual of sd
    ``residual_sd_deg`` (:data:`controller.sim.gait.ZERO_RESIDUAL_SD_DEG`, its sources).
    Off: the raw encoder angles, fit and per-donning cuff offsets included."""

    enabled: bool = False
    residual_sd_deg: float = gait.ZERO_RESIDUAL_SD_DEG

    def __post_init__(self) -> None:
        if not 0.0 <= self.residual_sd_deg <= 10.0:
            raise ValueError(
                f"[zeroing] residual_sd_deg must be in [0, 10] deg, got {self.residual_sd_deg}"
            )


@dataclass(frozen=True)
class Protocol:
    name: str
    population: str
    stabilization_s: float
    personalization_s: float
    forgetting_s: float
    testing_s: float
    tasks: dict[str, TaskSpec]
    personalization: tuple[str, ...]
    forgetting: tuple[str, ...]
    #: Patient variability of the simulated cohort (``[variability]`` in the TOML).
    variability: gait.Variability = gait.DEFAULT_VARIABILITY
    #: Zeroing at every donning (``[zeroing]``); off when the TOML has no such table.
    zeroing: Zeroing = Zeroing()
    #: What the patient does within each trial, by trial time (``[[events]]``): each trial
    #: gets the events that fall at least ``EVENT_MARGIN_S`` before its end.
    events: tuple[TrialEvent, ...] = ()

    def _trial(self, phase: str, task: TaskSpec, duration_s: float) -> TrialSpec:
        stab = self.stabilization_s
        end = stab + duration_s - EVENT_MARGIN_S
        events = _complete(tuple(e for e in self.events if e.at_s < end))
        return TrialSpec(phase, task, duration_s, stab, events)

    def case(self, forgetting_task: str) -> list[TrialSpec]:
        """The trials of one forgetting case, in order."""
        trials = [
            self._trial("personalization", self.tasks[n], self.personalization_s)
            for n in self.personalization
        ]
        trials.append(self._trial("forgetting", self.tasks[forgetting_task], self.forgetting_s))
        trials += [
            self._trial("testing", self.tasks[n], self.testing_s)
            for n in self.personalization
            if n != forgetting_task
        ]
        return trials

    def simulated_s(self) -> float:
        per_case = sum(t.duration_s + t.stabilization_s for t in self.case(self.forgetting[0]))
        return per_case * len(self.forgetting)


#: An event this close to a trial's end is left out of it (nothing left to measure).
EVENT_MARGIN_S = 2.0


def _complete(events: tuple[TrialEvent, ...]) -> tuple[TrialEvent, ...]:
    """A trial's events, without a stop whose walk fell outside it: the patient walks
    on (a trial never ends standing, as a clinician stops the trial, not the patient)."""
    if events and events[-1].kind == "stop":
        return events[:-1]
    return events


def pair_name(forgetting: TaskSpec, testing: TaskSpec) -> str:
    """Classify a forgetting-testing pair into the paper's five pairs."""
    same_speed = forgetting.speed_name == testing.speed_name
    if testing.task == "LG":
        if same_speed:
            raise ValueError("testing on the forgetting task itself is not a pair")
        return PAIR_NAMES[0]
    base = 1 if testing.task == "RA" else 3
    return PAIR_NAMES[base if same_speed else base + 1]


def _variability(table: Any, path: Path) -> gait.Variability:
    """``[variability]``: any field of :class:`gait.Variability`; ``none = true`` for all off."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [variability] must be a table")
    fields = set(gait.Variability.__dataclass_fields__)
    table = dict(table)
    base = gait.NO_VARIABILITY if table.pop("none", False) else gait.DEFAULT_VARIABILITY
    bad = sorted(set(table) - fields)
    if bad:
        raise ConfigError(
            f"{path}: unknown [variability] key(s) {', '.join(bad)}; accepted: "
            f"none, {', '.join(sorted(fields))}"
        )
    try:
        return replace(base, **table)
    except TypeError as exc:
        raise ConfigError(
            f"{path}: [variability] values must be numbers or true/false ({exc})"
        ) from None


def _zeroing(table: Any) -> Zeroing:
    """``[zeroing]``: ``enabled`` (true/false) and ``residual_sd_deg`` (deg). Called
    inside :func:`load_protocol`, which prefixes the file's path to any error."""
    if not isinstance(table, dict):
        raise ConfigError("[zeroing] must be a table")
    bad = sorted(set(table) - {"enabled", "residual_sd_deg"})
    if bad:
        raise ConfigError(
            f"unknown [zeroing] key(s) {', '.join(bad)}; accepted: enabled, residual_sd_deg"
        )
    enabled = table.get("enabled", False)
    residual = table.get("residual_sd_deg", gait.ZERO_RESIDUAL_SD_DEG)
    if not isinstance(enabled, bool):
        raise ConfigError(f"[zeroing] enabled must be true or false, got {enabled!r}")
    if isinstance(residual, bool) or not isinstance(residual, int | float):
        raise ConfigError(f"[zeroing] residual_sd_deg must be a number, got {residual!r}")
    try:
        return Zeroing(enabled, float(residual))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _events(raw: Any, tasks: dict[str, TaskSpec]) -> tuple[TrialEvent, ...]:
    """``[[events]]``, checked, with every speed inside every task's simulated range."""
    try:
        events = parse_events(raw)
    except EventError as exc:
        raise ConfigError(str(exc)) from None
    for e in events:
        if e.kind != "speed":
            continue
        for t in tasks.values():
            lo, hi = gait.SPEED_LIMITS_MPS[t.task]
            if not lo <= e.speed_mps <= hi:
                raise ConfigError(
                    f"events: speed {e.speed_mps:g} m/s at {e.at_s:g} s is outside {t.name}'s "
                    f"range ({lo:g}-{hi:g} m/s); every trial takes the protocol's events"
                )
    return events


def load_protocol(path_or_name: str, protocols_dir: Path) -> Protocol:
    path = Path(path_or_name)
    if not path.suffix:
        path = protocols_dir / f"{path_or_name}.toml"
    if not path.exists():
        raise ConfigError(f"protocol not found: {path} (use 'paper' or a .toml file)")
    try:
        data: dict[str, Any] = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    try:
        speeds = {str(k): float(v) for k, v in data["speeds_mps"].items()}
        incline = float(data["incline_deg"])
        tasks: dict[str, TaskSpec] = {}
        for name in [*data["personalization"], *data["forgetting"]]:
            task, speed_name = name.split()
            if task not in gait.TASKS or speed_name not in speeds:
                raise ConfigError(
                    f"task {name!r} in {path}: expected '<LG|RA|RD> <{'|'.join(speeds)}>'"
                )
            tasks[name] = TaskSpec(
                name, task, speed_name, speeds[speed_name], 0.0 if task == "LG" else incline
            )
            # Building a segment checks the speed and incline against the simulator's range.
            gait.Segment(task, speeds[speed_name], 1.0, incline_deg=tasks[name].incline_deg)
        proto = Protocol(
            name=str(data.get("name", path.stem)),
            population=str(data.get("population", "hemiplegic")),
            stabilization_s=float(data["stabilization_s"]),
            personalization_s=float(data["personalization_s"]),
            forgetting_s=float(data["forgetting_s"]),
            testing_s=float(data["testing_s"]),
            tasks=tasks,
            personalization=tuple(data["personalization"]),
            forgetting=tuple(data["forgetting"]),
            variability=_variability(data.get("variability", {}), path),
            zeroing=_zeroing(data.get("zeroing", {})),
            events=_events(data.get("events"), tasks),
        )
    except KeyError as exc:
        raise ConfigError(f"{path}: missing key {exc.args[0]!r}") from exc
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    for f in proto.forgetting:
        if f not in proto.personalization:
            raise ConfigError(f"{path}: forgetting task {f!r} must also be a personalization task")
    return proto
