"""The runtime's trial state machine: which phase it is in, and who may move it.

``idle -> starting -> running -> stopping -> idle`` (:class:`RuntimePhase`), one trial at
a time, with the E-STOP latch beside it::

    idle ──reserve──► starting ──started──► running ──stopping──► stopping
      ▲                  │ release / ended                          │ ended
      └──────────────────┴──────────────────────────────────────────┘

``unavailable`` is ``idle`` while the device cannot be reached (asked at each look, never
stored). :meth:`TrialPhases.reserve` is the only way in, and a second caller is refused
at once (:class:`RuntimeBusy`) rather than queued behind the first; while the E-STOP is
latched it refuses (:class:`EStopLatched`) until :meth:`TrialPhases.clear_estop`.

Every transition takes one lock, held only for the transition itself; no process or
queue is touched under it. What a trial *is* (its plan, its result, its processes) is the
runtime's (``controller/runtime/runtime.py``); this class only needs a trial's ``plan.trial_id``,
``started_at`` and ``ending``.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Generic, Protocol, TypeVar

from controller.core.messages import RuntimePhase


class RuntimeError_(RuntimeError):
    """Base of the runtime's refusals; the message is a sentence for a person."""


class RuntimeBusy(RuntimeError_):
    """Another trial is starting, running or stopping."""


class EStopLatched(RuntimeError_):
    """The E-STOP is latched: no trial starts until it is cleared."""


class NotRunning(RuntimeError_):
    """There is no trial to stop."""


class _Trial(Protocol):
    @property
    def plan(self) -> Any: ...

    started_at: float | None
    ending: str | None


class _Flag(Protocol):
    def clear(self) -> None: ...


T = TypeVar("T", bound=_Trial)


class TrialPhases(Generic[T]):
    """The phase, the current trial and the E-STOP latch, and their transitions."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.phase = RuntimePhase.IDLE
        #: The trial between :meth:`begin` and :meth:`ended` (None: none).
        self.trial: T | None = None
        self.estop_latched = False
        #: When the E-STOP was latched (time.time()); None while not latched.
        self.estop_at: float | None = None

    def current(self, device_available: bool) -> RuntimePhase:
        """The phase as callers see it: ``unavailable`` for an idle runtime whose device
        cannot be reached."""
        if self.phase is RuntimePhase.IDLE and not device_available:
            return RuntimePhase.UNAVAILABLE
        return self.phase

    def reserve(self) -> None:
        """idle -> starting; refuses at once if not idle or the E-STOP is latched."""
        with self._lock:
            if self.estop_latched:
                raise EStopLatched("the E-STOP is latched; clear it before starting a trial")
            if self.phase is not RuntimePhase.IDLE:
                running = self.trial.plan.trial_id if self.trial else None
                what = f"trial {running} is {self.phase.value}" if running else "a trial"
                raise RuntimeBusy(f"{what}; stop it before starting another")
            self.phase = RuntimePhase.STARTING

    def release(self) -> None:
        """starting -> idle: a reservation that did not lead to a trial."""
        with self._lock:
            if self.phase is RuntimePhase.STARTING and self.trial is None:
                self.phase = RuntimePhase.IDLE

    def begin(self, trial: T) -> None:
        """The reserved runtime's trial (it stays ``starting`` until :meth:`started`)."""
        with self._lock:
            if self.phase is not RuntimePhase.STARTING or self.trial is not None:
                raise RuntimeBusy("reserve the runtime before starting a trial")
            self.trial = trial

    def started(self, trial: T) -> None:
        """starting -> running: the trial's loop has ticked."""
        with self._lock:
            trial.started_at = time.monotonic()
            if self.phase is RuntimePhase.STARTING:
                self.phase = RuntimePhase.RUNNING

    def stopping(self) -> T:
        """running -> stopping; the trial being stopped. Refuses (:class:`NotRunning`)
        unless a trial runs."""
        with self._lock:
            trial = self.trial
            if trial is None or self.phase is not RuntimePhase.RUNNING:
                phase = self.phase.value
                raise NotRunning(f"no trial is running (the runtime is {phase})")
            if trial.ending is None:
                trial.ending = "stop"
            self.phase = RuntimePhase.STOPPING
            return trial

    def ended(self, trial: T) -> None:
        """-> idle, if ``trial`` is still the current one."""
        with self._lock:
            if self.trial is trial:
                self.trial = None
                self.phase = RuntimePhase.IDLE

    def latch_estop(self) -> None:
        """Latch the E-STOP (takes no lock: an E-STOP never waits)."""
        self.estop_latched = True
        self.estop_at = time.time()

    def clear_estop(self, flag: _Flag) -> None:
        """Release the latch (and ``flag``, the controller's); refused while a trial is
        still ending."""
        with self._lock:
            if self.trial is not None:
                raise RuntimeBusy("the trial is still ending; clear the E-STOP once it has ended")
            flag.clear()
            self.estop_latched = False
            self.estop_at = None
