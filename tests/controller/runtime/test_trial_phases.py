"""The runtime's trial state machine on its own: phases, refusals, the E-STOP latch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pytest

from controller.core.messages import RuntimePhase
from controller.runtime.trial_phases import EStopLatched, NotRunning, RuntimeBusy, TrialPhases


@dataclass
class _Plan:
    trial_id: int


@dataclass
class _Trial:
    plan: Any = field(default_factory=lambda: _Plan(7))
    started_at: float | None = None
    ending: str | None = None


class _Flag:
    cleared = False

    def clear(self) -> None:
        self.cleared = True


def test_a_trial_goes_idle_starting_running_stopping_idle() -> None:
    phases: TrialPhases[_Trial] = TrialPhases()
    assert phases.current(True) is RuntimePhase.IDLE
    assert phases.current(False) is RuntimePhase.UNAVAILABLE
    phases.reserve()
    assert phases.current(False) is RuntimePhase.STARTING
    with pytest.raises(RuntimeBusy, match="a trial; stop it"):
        phases.reserve()
    trial = _Trial()
    phases.begin(trial)
    with pytest.raises(RuntimeBusy, match="reserve the runtime"):
        phases.begin(_Trial())
    with pytest.raises(NotRunning, match="the runtime is starting"):
        phases.stopping()
    phases.started(trial)
    assert trial.started_at is not None and phases.phase is RuntimePhase.RUNNING
    with pytest.raises(RuntimeBusy, match="trial 7 is running"):
        phases.reserve()
    assert phases.stopping() is trial and trial.ending == "stop"
    assert phases.phase is RuntimePhase.STOPPING
    phases.ended(_Trial())  # not the current trial: nothing changes
    assert phases.trial is trial
    phases.ended(trial)
    assert phases.trial is None and phases.phase is RuntimePhase.IDLE


def test_a_reservation_given_back_is_idle_again() -> None:
    phases: TrialPhases[_Trial] = TrialPhases()
    phases.reserve()
    phases.release()
    assert phases.phase is RuntimePhase.IDLE


def test_the_estop_latch_refuses_starts_until_cleared_and_clears_only_once_ended() -> None:
    phases: TrialPhases[_Trial] = TrialPhases()
    phases.reserve()
    trial = _Trial(ending="estop")
    phases.begin(trial)
    phases.latch_estop()
    assert phases.estop_latched and phases.estop_at is not None
    flag = _Flag()
    with pytest.raises(RuntimeBusy, match="still ending"):
        phases.clear_estop(flag)
    assert not flag.cleared
    phases.ended(trial)
    with pytest.raises(EStopLatched):
        phases.reserve()
    phases.clear_estop(flag)
    assert flag.cleared and not phases.estop_latched and phases.estop_at is None
    phases.reserve()
