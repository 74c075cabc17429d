"""What the patient does within a trial besides walking steadily: stop, walk, trip, speed.

A treadmill session is not one steady walk: the clinician stops the belt, the patient
pauses holding the rails, trips, or the belt speed is changed. These moments are one
list, the same everywhere they are given (docs/architecture.md, "Patients who stop"):

.. code-block:: toml

    [[events]]
    at_s = 20.0          # trial time, seconds from the trial's start
    kind = "stop"        # stop | walk | trip | speed
    [[events]]
    at_s = 26.0
    kind = "walk"
    [[events]]
    at_s = 40.0
    kind = "speed"
    speed_mps = 0.8      # the new belt speed (speed only)

in a protocol file for ``hipexo evaluate`` (per trial), in a file for ``hipexo trial
--events FILE`` and ``hipexo sim-device --events FILE``, and under ``[sim]`` of the
config for the simulated exoskeleton of ``hipexo serve``. How the simulated patient
performs each is :mod:`controller.sim.events`; the controller never reads this list (it
must notice a stop from the patient's signals, as on a real treadmill).

This module is pure (no NumPy): the config, the CLI and the API validate with it.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any


class EventKind(StrEnum):
    STOP = "stop"
    WALK = "walk"
    TRIP = "trip"
    SPEED = "speed"


EVENT_KINDS: tuple[str, ...] = tuple(k.value for k in EventKind)


class EventError(ValueError):
    """An event list is invalid; the message names the entry, the field and what is accepted."""


@dataclass(frozen=True)
class TrialEvent:
    """One thing the patient does at trial time ``at_s``."""

    at_s: float
    kind: str
    #: The new belt speed of a ``speed`` event (m/s); 0 for the other kinds.
    speed_mps: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise EventError(f"kind must be one of {', '.join(EVENT_KINDS)}, got {self.kind!r}")
        if not (isinstance(self.at_s, int | float) and math.isfinite(self.at_s)):
            raise EventError(f"at_s must be a finite number of seconds, got {self.at_s!r}")
        if self.at_s < 0:
            raise EventError(f"at_s must be >= 0 (trial time), got {self.at_s}")
        if self.kind == EventKind.SPEED:
            if not (math.isfinite(self.speed_mps) and self.speed_mps > 0):
                raise EventError(f"a speed event needs speed_mps > 0, got {self.speed_mps!r}")
        elif self.speed_mps:
            raise EventError(f"speed_mps belongs to speed events only, not to {self.kind!r}")

    def record(self) -> dict[str, Any]:
        out: dict[str, Any] = {"at_s": self.at_s, "kind": self.kind}
        if self.kind == EventKind.SPEED:
            out["speed_mps"] = self.speed_mps
        return out


def _entry(raw: Any, where: str) -> TrialEvent:
    if not isinstance(raw, Mapping):
        raise EventError(f"{where}: each event must be a table, got {type(raw).__name__}")
    unknown = sorted(set(raw) - {"at_s", "kind", "speed_mps"})
    if unknown:
        raise EventError(
            f"{where}: unknown key(s) {', '.join(unknown)}; accepted: at_s, kind, speed_mps"
        )
    for key in ("at_s", "kind"):
        if key not in raw:
            raise EventError(f"{where}: {key} is missing")
    at_s, speed = raw["at_s"], raw.get("speed_mps", 0.0)
    for key, value in (("at_s", at_s), ("speed_mps", speed)):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise EventError(f"{where}: {key} must be a number, got {value!r}")
    if not isinstance(raw["kind"], str):
        raise EventError(f"{where}: kind must be one of {', '.join(EVENT_KINDS)}")
    try:
        return TrialEvent(float(at_s), raw["kind"], float(speed))
    except EventError as exc:
        raise EventError(f"{where}: {exc}") from None


def check_sequence(events: Sequence[TrialEvent], where: str = "events") -> tuple[TrialEvent, ...]:
    """Events in time order, as a patient can perform them: a ``walk`` only after a
    ``stop``, no ``stop`` or ``trip`` while already standing, two events not at one time."""
    ordered = tuple(sorted(events, key=lambda e: e.at_s))
    standing = False
    for i, e in enumerate(ordered):
        if i and e.at_s == ordered[i - 1].at_s:
            raise EventError(f"{where}: two events at {e.at_s} s; give each its own time")
        if e.kind == EventKind.WALK and not standing:
            raise EventError(f"{where}: 'walk' at {e.at_s} s, but the patient is walking")
        if e.kind in (EventKind.STOP, EventKind.TRIP) and standing:
            raise EventError(f"{where}: '{e.kind}' at {e.at_s} s while the patient stands")
        if e.kind == EventKind.STOP:
            standing = True
        elif e.kind == EventKind.WALK:
            standing = False
    return ordered


def parse_events(raw: Any, where: str = "events") -> tuple[TrialEvent, ...]:
    """The ``[[events]]`` list of a TOML document (already parsed), checked."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise EventError(f"{where} must be a list of tables ([[events]]), got {raw!r}")
    return check_sequence([_entry(r, f"{where}[{i}]") for i, r in enumerate(raw)], where)


def load_events(path: str | Path) -> tuple[TrialEvent, ...]:
    """The ``[[events]]`` of a TOML file (``hipexo trial --events FILE``)."""
    p = Path(path)
    if not p.is_file():
        raise EventError(f"events file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise EventError(f"{p} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"events"})
    if unknown:
        raise EventError(f"{p}: unknown key(s) {', '.join(unknown)}; accepted: [[events]]")
    return parse_events(data.get("events"), f"{p}: events")


def shifted(events: Iterable[TrialEvent], by_s: float) -> tuple[TrialEvent, ...]:
    """The events ``by_s`` later (a protocol trial's events counted from its start)."""
    return tuple(TrialEvent(e.at_s + by_s, e.kind, e.speed_mps) for e in events)
