"""When an online update leaves, and the heel-strike ticks it carries: one schedule.

The paper's rate: every ``trigger_every_heel_strikes``-th heel strike of a side, the
last ``cycles_per_update`` gait cycles of that side are handed to the adaptation. Two
callers walk this schedule and must agree tick for tick:

* the 100 Hz control loop (:mod:`controller.control.loop`), one heel strike at a time as the
  events arrive;
* the offline evaluation (:func:`controller.research.evaluation.stream_side`), which feeds the
  same heel-strike ticks from a simulated trial.

An :class:`AdaptationSchedule` per side counts the heel strikes and keeps the last few;
:meth:`~AdaptationSchedule.heel_strike` says whether this one triggers an update and,
if so, which heel strikes bound its cycles (:class:`Due`). A label that is timed
retrospectively (kinematic heel strikes) is known only a little after the trigger: the
caller then :meth:`~AdaptationSchedule.hold`\\ s the update with its label ticks until
the tick they are all known, and :meth:`~AdaptationSchedule.due` lets it leave at that
tick (a later trigger of the same side replaces an update still held).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

from controller.core.config import AdaptationConfig


@dataclass(frozen=True)
class Due:
    """An update the schedule lets leave: when, and the heel strikes bounding its cycles."""

    #: The tick the update leaves at (the trigger, or the tick its labels are all known).
    tick: int
    #: The heel strikes as they arrived (``cycles + 1`` of them, oldest first).
    detections: tuple[int, ...]
    #: The label tick of each (the detections themselves unless timed otherwise): the
    #: bounds of the update's cycles.
    labels: tuple[int, ...]

    def fits(self, rf: int, oldest: int = 0) -> bool:
        """Labels strictly increasing, with a model window (``rf`` samples) of history
        before the first no earlier than tick ``oldest``: an update that can be built."""
        lab = self.labels
        increasing = all(b > a for a, b in zip(lab, lab[1:], strict=False))
        return increasing and lab[0] - (rf - 1) >= oldest


class AdaptationSchedule:
    """One side's update schedule: which heel strike triggers, what it carries, when."""

    def __init__(self, trigger_every: int, cycles: int) -> None:
        if trigger_every < 1 or cycles < 1:
            raise ValueError("trigger_every and cycles must be >= 1")
        self.trigger_every = trigger_every
        self.cycles = cycles
        #: Heel strikes counted so far.
        self.count = 0
        # (tick, label) of the last heel strikes: enough for one update, and at least two
        # (the last cycle) for a caller scoring it.
        self._strikes: deque[tuple[int, int]] = deque(maxlen=max(cycles + 1, 2))
        self._held: Due | None = None

    @classmethod
    def from_config(cls, cfg: AdaptationConfig) -> AdaptationSchedule:
        return cls(cfg.trigger_every_heel_strikes, cfg.cycles_per_update)

    def heel_strike(self, tick: int, label: int | None = None) -> Due | None:
        """Count a heel strike that arrived at ``tick`` (labelled at ``label``, default
        ``tick``); the update it triggers, leaving at ``tick``, or None."""
        self._strikes.append((tick, tick if label is None else label))
        self.count += 1
        if self.count % self.trigger_every or len(self._strikes) < self.cycles + 1:
            return None
        last = list(self._strikes)[-(self.cycles + 1) :]
        return Due(tick, tuple(t for t, _ in last), tuple(lab for _, lab in last))

    def interrupt(self) -> None:
        """The gait was interrupted (the patient stopped): no cycle spans the pause, so
        the next update waits for ``cycles`` whole cycles after walking resumes."""
        self._strikes.clear()
        self._held = None

    def last_cycle(self) -> tuple[int, int] | None:
        """The last two heel strikes' ticks (the cycle just ended), or None."""
        if len(self._strikes) < 2:
            return None
        return self._strikes[-2][0], self._strikes[-1][0]

    def hold(self, due: Due, labels: Sequence[int], ready_tick: int) -> None:
        """``due`` leaves at ``ready_tick`` instead, carrying ``labels`` (known only
        then); it replaces an update of this side still held."""
        self._held = replace(due, tick=int(ready_tick), labels=tuple(int(v) for v in labels))

    def due(self, tick: int) -> Due | None:
        """The held update if it may leave at ``tick`` (it is then no longer held)."""
        held = self._held
        if held is None or tick < held.tick:
            return None
        self._held = None
        return held
