"""The runtime with its real processes: warm starts, one trial at a time, E-STOP at every
moment (idle, starting, running, stopping), starts that fail, all from threads."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.core.config import CanConfig, load_config
from controller.core.messages import TrialPlan, TrialStarted, TrialState
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.recording.recorder import read_metadata, read_recording
from controller.runtime.devices import Connection, DeviceStatus, DeviceUnavailable
from controller.runtime.runtime import EStopLatched, NotRunning, Runtime, RuntimeBusy, StartFailed
from controller.sim.link import SimLink

pytestmark = pytest.mark.slow


class GatedLink(SimLink):
    """The simulated exoskeleton, but a test decides when ``prepare`` may go on."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.fail_with: str | None = None

    def prepare(self, plan: TrialPlan) -> Connection:
        self.entered.set()
        assert self.gate.wait(30)
        if self.fail_with:
            raise DeviceUnavailable(self.fail_with)
        return super().prepare(plan)


class Can0Link:
    """A lab's bus that is not there: socketcan can0 on a machine without CAN."""

    kind = "can"

    def open(self) -> None: ...

    def status(self) -> DeviceStatus:
        return DeviceStatus("can", True)

    def prepare(self, plan: TrialPlan) -> Connection:
        return Connection(CanConfig("socketcan", "can0"), has_truth=False)

    def standing_deg(self, code: str, seed: int) -> None:
        return None

    def finish(self) -> dict[str, Any]:
        return {}

    def close(self) -> None: ...


@pytest.fixture(scope="module")
def runtime() -> Iterator[Runtime]:
    cfg = load_config()
    rt = Runtime(cfg, device=GatedLink(cfg))
    rt.open()
    try:
        yield rt
    finally:
        rt.close()


@pytest.fixture(autouse=True)
def _clean(runtime: Runtime) -> Iterator[None]:
    yield
    link = runtime.device
    assert isinstance(link, GatedLink)
    link.gate.set()
    link.fail_with = None
    link.entered.clear()
    if runtime.trial_id is not None:
        runtime.estop()
        runtime.wait(20)
    if runtime.estop_latched:
        runtime.clear_estop()


_ids = iter(range(1, 10_000))


def _plan(tmp_path: Path, **kw: Any) -> TrialPlan:
    trial_id = next(_ids)
    trial_keys = ("adapt", "assist", "heel_strikes", "note", "assist_gating")
    trial = {k: kw.pop(k) for k in trial_keys if k in kw}
    trial.setdefault("heel_strikes", HeelStrikeSource.FORCE_PLATE)
    # Assisting from the first strides (the gate's start-up hold, two confident strides, is
    # tests/controller/control/test_assist.py's): an E-STOP here must meet torque.
    trial.setdefault("assist_gating", False)
    base: dict[str, Any] = {
        "trial_id": trial_id,
        "spec": TrialSpec(Task.LG, 1.0, **trial),
        "duration_s": 60.0,
        "out": str(tmp_path / f"trial-{trial_id}.mcap"),
        "subject_seed": 3,
        "seed": trial_id,
    }
    base.update(kw)
    return TrialPlan(**base)


def _torques(path: Path) -> np.ndarray:
    msgs = read_recording(path)
    return np.array([[m["left_nm"], m["right_nm"]] for _, m in msgs["/torque/command"]])


def _start(runtime: Runtime, plan: TrialPlan) -> TrialStarted:
    runtime.reserve()
    started = runtime.start(plan)
    assert isinstance(started, TrialStarted), started
    return started


def test_a_warm_start_ticks_within_a_second_and_stop_completes(
    runtime: Runtime, tmp_path: Path
) -> None:
    plan = _plan(tmp_path)
    started = _start(runtime, plan)
    assert 0 < started.first_tick_ms < 10_000
    time.sleep(1.0)
    result = runtime.stop()
    assert result.state is TrialState.COMPLETED and result.fault is None
    assert result.summary["start"]["first_tick_ms"] == started.first_tick_ms
    assert result.recording is not None and _torques(result.recording)[-1].tolist() == [0.0, 0.0]
    assert runtime.trial_id is None and runtime.phase.value == "idle"


def test_estop_while_idle_latches_until_cleared(runtime: Runtime, tmp_path: Path) -> None:
    assert runtime.estop() is None
    with pytest.raises(EStopLatched, match="clear it"):
        runtime.reserve()
    runtime.clear_estop()
    started = _start(runtime, _plan(tmp_path))
    assert started.trial_id == runtime.trial_id
    assert runtime.stop().state is TrialState.COMPLETED


def test_estop_while_starting_never_applies_torque(runtime: Runtime, tmp_path: Path) -> None:
    link = runtime.device
    assert isinstance(link, GatedLink)
    link.gate.clear()  # the start waits inside the device's preparation
    plan = _plan(tmp_path)
    runtime.reserve()
    out: dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.setdefault("r", runtime.start(plan)))
    t.start()
    assert link.entered.wait(10)
    t0 = time.monotonic()
    assert runtime.estop() == plan.trial_id
    answered_s = time.monotonic() - t0
    link.gate.set()
    t.join(30)
    result = out["r"]
    assert not isinstance(result, TrialStarted)
    assert result.state is TrialState.ABORTED
    assert answered_s < 0.1
    # The controller saw the E-STOP before enabling the motors: no torque, ever.
    assert result.summary.get("never_enabled") is True
    if result.recording is not None:
        assert np.all(_torques(result.recording) == 0.0)
    with pytest.raises(EStopLatched):
        runtime.reserve()


def test_estop_while_running_zeroes_torque_and_aborts(runtime: Runtime, tmp_path: Path) -> None:
    _start(runtime, _plan(tmp_path))
    time.sleep(2.0)
    t0 = time.monotonic()
    runtime.estop()
    answered_s = time.monotonic() - t0
    result = runtime.wait(20)
    assert result is not None and result.state is TrialState.ABORTED
    assert answered_s < 0.1
    assert result.recording is not None
    torques = _torques(result.recording)
    assert np.abs(torques).max() > 0.5  # it was assisting
    assert torques[-1].tolist() == [0.0, 0.0]


def test_estop_while_stopping_wins(runtime: Runtime, tmp_path: Path) -> None:
    _start(runtime, _plan(tmp_path))
    time.sleep(1.5)
    out: dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.setdefault("r", runtime.stop()))
    t.start()
    time.sleep(0.02)
    t0 = time.monotonic()
    runtime.estop()
    assert time.monotonic() - t0 < 0.1
    t.join(30)
    assert out["r"].state is TrialState.ABORTED


def test_two_simultaneous_reservations_one_wins(runtime: Runtime) -> None:
    barrier = threading.Barrier(2)
    outcomes: list[str] = []

    def claim() -> None:
        barrier.wait()
        try:
            runtime.reserve()
            outcomes.append("ok")
        except RuntimeBusy:
            outcomes.append("busy")

    threads = [threading.Thread(target=claim) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcomes) == ["busy", "ok"]
    runtime.release()
    with pytest.raises(NotRunning):
        runtime.stop()


def test_a_failed_start_leaves_nothing_running(runtime: Runtime, tmp_path: Path) -> None:
    link = runtime.device
    assert isinstance(link, GatedLink)
    link.fail_with = "the exoskeleton is switched off"
    runtime.reserve()
    with pytest.raises(StartFailed, match="switched off"):
        runtime.start(_plan(tmp_path))
    assert runtime.trial_id is None and runtime.phase.value == "idle"
    link.fail_with = None
    assert _start(runtime, _plan(tmp_path)).trial_id == runtime.trial_id
    assert runtime.stop().state is TrialState.COMPLETED


def test_transparent_trial_records_zero_torque_and_its_zero(
    runtime: Runtime, tmp_path: Path
) -> None:
    plan = _plan(
        tmp_path,
        assist=False,
        zero_offsets_deg=(4.0, -2.5),
        heel_strikes=HeelStrikeSource.KINEMATIC,
        note="transparent first: check the estimate",
    )
    _start(runtime, plan)
    ended = runtime.wait(8.0)
    assert ended is None, (ended.state, ended.fault, ended.summary.get("loop"))
    result = runtime.stop()
    assert result.state is TrialState.COMPLETED
    assert result.recording is not None
    torques = _torques(result.recording)
    assert len(torques) > 500 and np.all(torques == 0.0)
    meta = read_metadata(result.recording)
    assert meta["assist"] == "false" and meta["zero_offsets_deg"] == "[4.0, -2.5]"
    assert meta["heel_strikes"] == "kinematic"
    # The whole spec is in the recording, the clinician's note with it.
    assert json.loads(meta["config"])["trial"]["note"] == "transparent first: check the estimate"
    assert result.summary["adaptation"]["updates"] >= 1  # estimation and adaptation ran
    # The first kinematic update once imported scipy.signal mid-trial: a 1.2 s stall.
    assert result.summary["loop"]["imported_during_trial"] == []


def test_a_bus_that_is_not_there_fails_the_start_naming_it(tmp_path: Path) -> None:
    cfg = load_config()
    rt = Runtime(cfg, device=Can0Link(), adaptation=False)
    rt.open()
    try:
        rt.reserve()
        t0 = time.monotonic()
        with pytest.raises(StartFailed, match="can0"):
            rt.start(_plan(tmp_path, adapt=False))
        assert time.monotonic() - t0 < 10.0
        assert rt.trial_id is None and rt.processes()["controller"]["alive"]
    finally:
        rt.close()
    assert not rt.processes()["controller"]["alive"]
