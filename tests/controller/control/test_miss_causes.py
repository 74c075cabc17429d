"""Every missed deadline of the loop has a cause: a collection, a late wake-up, the bus,
the hand-back of updates or the tick's own work - judged against the canary (the host)
by the runtime; and collections are kept out of the ticks.

The loop runs on a fake clock against a scripted exoskeleton (tests/controller/control/
test_stalls.py's rig): each late tick is made by one of the causes on purpose."""

from __future__ import annotations

import gc
import threading
from typing import Any

import numpy as np
import pytest

from controller.control.loop import MISS_CAUSES, ControlLoop, LoopSpec
from controller.control.safety import torque_limit_nm
from controller.control.torque import TorqueProfiles
from controller.core.config import load_config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.estimator.tcn import TCN
from controller.runtime.canary import CanaryBatch, CanaryMonitor
from controller.runtime.runtime import miss_causes
from controller.sim import gait
from tests.controller.control.test_loop import MODELS, FakeClock, ScriptedExo

LATE_AT = (150, 300)


@pytest.fixture(scope="module")
def models() -> list[TCN]:
    return [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]


class LateExo(ScriptedExo):
    """At the ticks ``LATE_AT`` the clock jumps by 30 ms: in the read ("bus"), in a
    garbage collection the read triggers ("gc"), or in the sleep before the tick
    ("wake", see :class:`LateSleep`)."""

    def __init__(self, rec: gait.GaitRecording, clock: FakeClock, how: str) -> None:
        super().__init__(rec)
        self.clock, self.how = clock, how
        self.reads = 0
        self.armed = False

    def read(self) -> Any:
        self.reads += 1
        if self.reads in LATE_AT:
            if self.how == "bus":
                self.clock.t += 0.03
            elif self.how == "gc":
                self.armed = True
                gc.collect()
        return super().read()

    def on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "stop" and self.armed:
            self.armed = False
            self.clock.t += 0.03  # the collection took 30 ms


def _run(models: list[TCN], how: str, gc_enabled: bool = True) -> dict[str, Any]:
    cfg = load_config()
    rec = gait.simulate(gait.make_subject("hemiplegic", 4), [gait.Segment("LG", 1.0, 5)], 4)
    profiles = TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), torque_limit_nm(cfg))
    clock = FakeClock()
    exo = LateExo(rec, clock, how)
    sleeps = [0]

    def sleep(dt: float) -> None:
        sleeps[0] += 1
        clock.sleep(dt + (0.03 if how == "wake" and sleeps[0] in LATE_AT else 0.0))

    spec = LoopSpec(
        TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE), len(rec) / 100.0
    )
    loop = ControlLoop(cfg, spec, exo, models, profiles, clock=clock, sleep=sleep)
    gc.callbacks.insert(0, exo.on_gc)  # before the loop's own: it sees the 30 ms
    was = gc.isenabled()
    if not gc_enabled:
        gc.disable()
    try:
        return loop.run(threading.Event())["loop"]
    finally:
        gc.callbacks.remove(exo.on_gc)
        if was:
            gc.enable()


@pytest.mark.parametrize("how", ["bus", "gc", "wake"])
def test_each_late_tick_is_given_its_cause(models: list[TCN], how: str) -> None:
    loop = _run(models, how)
    assert loop["missed_deadlines"] == len(LATE_AT)
    assert loop["miss_causes"] == {how: len(LATE_AT)}
    assert loop["missed_cause"] == [how] * len(LATE_AT)
    assert all(d[how] == pytest.approx(30.0, abs=1.0) for d in loop["miss_detail"])
    assert set(loop["miss_causes"]) <= set(MISS_CAUSES)


def test_with_automatic_collection_off_the_loop_collects_between_ticks(
    models: list[TCN],
) -> None:
    loop = _run(models, "none", gc_enabled=False)
    assert loop["missed_deadlines"] == 0
    assert loop["slack_collections"]["count"] > 0
    assert gc.isenabled()  # the test's own state is back


def test_the_runtime_judges_wakes_against_the_canary() -> None:
    monitor = CanaryMonitor()
    deadlines = np.arange(100) * 0.01 + 1000.0
    late = np.zeros(100)
    late[20] = 0.02  # the host held the canary 20 ms at 1000.20 s
    monitor.add(CanaryBatch(deadlines, late))
    misses = [1000.20, 1000.50, 1000.60, 1000.70, 5000.0]
    causes = ["wake", "wake", "compute", "gc", "wake"]
    assert miss_causes(misses, causes, monitor) == {
        "host": 1,  # woke late with the canary
        "gil_wait": 1,  # woke late, the canary on time: the process's own threads
        "compute": 1,
        "gc": 1,
        "wake": 1,  # no canary watching then
    }
    assert sum(miss_causes(misses, causes, monitor).values()) == len(misses)
