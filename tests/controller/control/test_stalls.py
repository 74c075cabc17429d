"""Gaps in the loop's commands (a stalled controller or host) never end in a torque step.

The loop runs on a fake clock against a scripted exoskeleton; a stall is the clock jumping
forward between two ticks, exactly what a SIGSTOPped process sees when it is continued.
The same behaviour against the real processes is in
``tests/controller/runtime/test_process_stalls.py``.
"""

from __future__ import annotations

import re
import threading
from dataclasses import replace

import numpy as np
import pytest

from controller.control.loop import ControlLoop, LoopSpec
from controller.control.safety import TorqueGuard, torque_limit_nm
from controller.control.torque import TorqueProfiles
from controller.core.config import Config, load_config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.estimator.tcn import TCN
from controller.sim import gait
from tests.controller.control.test_loop import MODELS, FakeClock, ScriptedExo


class StallingExo(ScriptedExo):
    """Right after the command of tick ``at - 1`` the clock jumps by ``stall_s`` (the
    process was stopped there); ``on_stall`` is set then (a Stop arriving meanwhile)."""

    def __init__(
        self,
        rec: gait.GaitRecording,
        clock: FakeClock,
        at: int,
        stall_s: float,
        on_stall: threading.Event | None = None,
    ) -> None:
        super().__init__(rec)
        self.clock, self.at, self.stall_s, self.on_stall = clock, at, stall_s, on_stall

    def send(self, torque_nm: tuple[float, float]) -> None:
        super().send(torque_nm)
        if len(self.sent) == self.at:
            self.clock.t += self.stall_s
            if self.on_stall is not None:
                self.on_stall.set()


@pytest.fixture(scope="module")
def models() -> list[TCN]:
    return [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]


def _run(
    models: list[TCN],
    stall_s: float,
    cfg: Config | None = None,
    shutdown: threading.Event | None = None,
    at: int = 400,
) -> tuple[ControlLoop, StallingExo, dict]:  # type: ignore[type-arg]
    cfg = cfg or load_config()
    rec = gait.simulate(gait.make_subject("hemiplegic", 4), [gait.Segment("LG", 1.0, 8)], 4)
    profiles = TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), torque_limit_nm(cfg))
    clock = FakeClock()
    shutdown = shutdown or threading.Event()
    exo = StallingExo(rec, clock, at, stall_s, on_stall=shutdown if shutdown.is_set() else None)
    if shutdown.is_set():  # a Stop that arrives during the stall
        shutdown.clear()
        exo.on_stall = shutdown
    spec = LoopSpec(
        TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE), len(rec) / 100.0
    )
    loop = ControlLoop(cfg, spec, exo, models, profiles, clock=clock, sleep=clock.sleep)
    return loop, exo, loop.run(shutdown)


@pytest.fixture(scope="module")
def peak(models: list[TCN]) -> int:
    """The tick of the largest torque between 3 and 6 s, without a stall: the moment a
    stall hurts most."""
    _, exo, _ = _run(models, stall_s=0.0)
    sent = np.abs(np.array(exo.sent))
    return 300 + int(np.argmax(sent[300:600].max(axis=1)))


def test_after_a_stall_the_command_restarts_from_zero_and_fades_in(
    models: list[TCN], peak: int
) -> None:
    loop, exo, summary = _run(models, stall_s=0.12, at=peak)
    sent = np.abs(np.array(exo.sent))
    before, after = sent[peak - 1], sent[peak : peak + 20]
    assert before.max() > 2.0  # it was assisting when the controller stalled
    # The guard's fade-in: gain grows by 1/20 per tick, so tick j after the gap commands
    # at most (j + 1) / 20 of the limit - never the old command at once.
    limit = torque_limit_nm(load_config())
    ramp = np.minimum(1.0, (np.arange(1, 21) / 20.0))[:, None] * limit
    assert np.all(after <= ramp + 1e-9), after[:5]
    assert after[0].max() < 1.0 and after[0].max() < before.max() / 3
    assert sent[peak + 100 :].max() > 2.0  # ... and assists again afterwards
    stalls = summary["loop"]["stalls"]
    assert stalls["count"] == 1 and stalls["over_watchdog"] == 1
    # The stall itself, plus at most the one tick the loop re-anchors to.
    assert 120.0 <= stalls["longest_ms"] <= 130.0
    assert summary["fault"] is None
    assert any(re.search(r"stall: no command for 1[23]0 ms", line) for line in summary["log"])


def test_a_stop_during_a_stall_fades_from_zero_not_from_the_old_command(
    models: list[TCN], peak: int
) -> None:
    stop = threading.Event()
    stop.set()  # (armed: set by the exoskeleton when the stall happens)
    base = load_config()
    # 1 N·m per tick: a fade from the old command would take several visible steps.
    cfg = replace(base, control=replace(base.control, slew_limit_nm_per_s=100.0))
    _, exo, summary = _run(models, stall_s=0.12, cfg=cfg, shutdown=stop, at=peak)
    sent = np.abs(np.array(exo.sent))
    assert sent[peak - 1].max() > 2.0
    # The loop sees the Stop after the stalled tick; what it sends from then on never
    # exceeds one fade-in step, and it ends at zero.
    assert sent[peak:].max() <= torque_limit_nm(load_config()) / 20.0 + 1e-9
    assert exo.sent[-1] == (0.0, 0.0) and summary["fault"] is None


def test_a_stall_longer_than_configured_is_the_fault_controller_stall(
    models: list[TCN], peak: int
) -> None:
    base = load_config()
    cfg = replace(base, control=replace(base.control, stall_fault_s=0.3))
    _, exo, summary = _run(models, stall_s=0.35, cfg=cfg, at=peak)
    assert re.match(r"controller_stall: no command for 3[56]0 ms", summary["fault"])
    assert summary["fault_kind"] == "controller_stall"  # routed by its kind, not its text
    assert "300 ms" in summary["fault"]
    sent = np.array(exo.sent)
    assert np.abs(sent[peak - 1]).max() > 2.0
    assert np.all(sent[peak:] == 0.0)  # not one command after the gap
    # The gap was the tick sent as exo.sent[peak - 1] (sent[0] is the zero command one
    # period before the first tick): the loop ends right there.
    assert summary["loop"]["ticks"] == peak
    # The same gap under the default 250 ms is a fault as well; 0.2 s under 0.3 s is not.
    _, _, s2 = _run(models, stall_s=0.2, cfg=cfg)
    assert s2["fault"] is None and s2["loop"]["stalls"]["count"] == 1


def test_short_late_ticks_are_not_stalls(models: list[TCN], peak: int) -> None:
    # 30 ms between two commands: two ticks missed, the motors' 50 ms watchdog did not trip.
    _, exo, summary = _run(models, stall_s=0.02, at=peak)
    sent = np.abs(np.array(exo.sent))
    assert summary["loop"]["stalls"]["count"] == 0
    assert sent[peak].max() > 2.0  # no restart: the motor still applied the command
    assert abs(sent[peak] - sent[peak - 1]).max() <= 400.0 / 100.0 + 1e-9


def test_the_guard_takes_the_lower_of_the_clinic_and_control_limits() -> None:
    base = load_config()
    cfg = replace(base, clinic=replace(base.clinic, torque_limit_nm=4.0))
    g = TorqueGuard.from_config(cfg)
    assert g.limit_nm == 4.0 == torque_limit_nm(cfg)
    assert max(g(30.0, True) for _ in range(100)) == 4.0
    assert TorqueGuard.from_config(base).limit_nm == base.control.torque_limit_nm
