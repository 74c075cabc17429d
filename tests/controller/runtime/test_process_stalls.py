"""A process that stalls instead of dying, against the runtime's real processes.

The fault is injected into a running assisted trial the way a host does it: SIGSTOP of
the controller (or the adaptation) process and, for a stall, SIGCONT a moment later. The
loop-level behaviour on a fake clock is in ``tests/controller/control/test_stalls.py``; here the
real heartbeat, the real motors' watchdog (the simulated device process over socketcand)
and the real recording are judged.

The lab's ``[control] stall_fault_s`` is set to 1 s here (not the default 250 ms), so a
stop of half a second is a stall the trial rides through with a fade-in, one of 1.4 s is
the fault ``controller_stall``, and one past the heartbeat's 2 s is ``controller_hung``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.core.config import load_config
from controller.core.messages import TrialPlan, TrialStarted, TrialState
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.recording.recorder import read_recording
from controller.runtime.runtime import HUNG_AFTER_S, Runtime
from controller.sim.link import SimLink

pytestmark = pytest.mark.slow

STALL_FAULT_S = 1.0
#: The guard's fade-in, per tick, as at a trial's start (0.2 s at 100 Hz).
FADE_STEP = 0.05


@pytest.fixture(scope="module")
def runtime() -> Iterator[Runtime]:
    cfg = load_config()
    cfg = replace(cfg, control=replace(cfg.control, stall_fault_s=STALL_FAULT_S))
    rt = Runtime(cfg, device=SimLink(cfg))
    rt.open()
    try:
        yield rt
    finally:
        rt.close()


_ids = iter(range(1, 10_000))


def _start(runtime: Runtime, tmp_path: Path) -> TrialPlan:
    trial_id = next(_ids)
    plan = TrialPlan(
        trial_id=trial_id,
        # Assisting from the first strides: the gate's start-up hold (two confident strides,
        # tests/controller/control/test_assist.py) would leave no torque to stall.
        spec=TrialSpec(
            Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE, assist_gating=False
        ),
        duration_s=60.0,
        out=str(tmp_path / f"trial-{trial_id}.mcap"),
        subject_seed=3,
        seed=trial_id,
    )
    runtime.reserve()
    started = runtime.start(plan)
    assert isinstance(started, TrialStarted), started
    return plan


def _pid(runtime: Runtime, name: str) -> int:
    pid = runtime.processes()[name]["pid"]
    assert isinstance(pid, int)
    return pid


def _pause(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def _commands(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Log times (s), commanded and applied torque (N·m, both sides) of a recording."""
    msgs = read_recording(path)["/torque/command"]
    t = np.array([ts for ts, _ in msgs], dtype=float)
    t = (t - t[0]) / 1e9
    cmd = np.array([[m["left_nm"], m["right_nm"]] for _, m in msgs])
    applied = np.array(  # None where the motor's reply was not in (JSON has no NaN)
        [[m["left_applied_nm"], m["right_applied_nm"]] for _, m in msgs], dtype=float
    )
    return t, cmd, applied


def _ready(runtime: Runtime, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        procs = runtime.processes()
        if runtime.phase.value == "idle" and procs["controller"].get("answering"):
            return
        time.sleep(0.1)
    raise AssertionError(f"the runtime did not become ready: {runtime.processes()}")


def test_a_short_stall_resumes_from_zero_and_fades_in(runtime: Runtime, tmp_path: Path) -> None:
    _ready(runtime)
    plan = _start(runtime, tmp_path)
    time.sleep(4.0)  # walking, assisted
    _pause(_pid(runtime, "controller"), 0.5)
    time.sleep(2.0)
    assert runtime.wait(0.0) is None, "a stall shorter than stall_fault_s ended the trial"
    result = runtime.stop()
    assert result.state is TrialState.COMPLETED, (result.fault, result.summary.get("loop"))
    stalls = result.summary["loop"]["stalls"]
    assert stalls["count"] >= 1 and stalls["longest_ms"] >= 450, stalls
    assert stalls["fault_after_ms"] == STALL_FAULT_S * 1e3  # the lab's setting, read
    t, cmd, applied = _commands(Path(plan.out))
    gaps = np.flatnonzero(np.diff(t) > 0.4)
    assert len(gaps) >= 1, "the recording shows no gap where the controller was stopped"
    after = gaps[-1] + 1
    # Before the stop the patient was assisted: there was torque to step back to.
    assert np.abs(cmd[after - 150 : after]).max() > 1.0
    # After it: no step. The command restarts at zero and grows at the fade-in, and so
    # does the torque the motor reports applying.
    limit = result.summary["torque_limit_nm"]
    envelope = np.minimum(1.0, FADE_STEP * np.arange(1, 11))[:, None] * limit + 1e-6
    assert np.all(np.abs(cmd[after : after + 10]) <= envelope), cmd[after : after + 10]
    seen = applied[after + 1 : after + 11]
    ok = np.isfinite(seen)
    bound = np.broadcast_to(envelope, seen.shape) * 1.1 + 0.1
    assert np.all(np.abs(seen[ok]) <= bound[ok]), seen
    assert np.abs(cmd[after : after + 300]).max() > 1.0  # the assistance came back


def test_a_stall_longer_than_configured_faults_controller_stall(
    runtime: Runtime, tmp_path: Path
) -> None:
    _ready(runtime)
    plan = _start(runtime, tmp_path)
    time.sleep(3.0)
    _pause(_pid(runtime, "controller"), 1.4)
    result = runtime.wait(10.0)
    assert result is not None, "the trial ran on after a stall over stall_fault_s"
    assert result.state is TrialState.FAULTED
    assert result.fault is not None and result.fault.startswith("controller_stall"), result.fault
    t, cmd, _ = _commands(Path(plan.out))
    after = np.flatnonzero(np.diff(t) > 1.0)[-1] + 1
    assert np.abs(cmd[after:]).max() <= 0.5  # faded from zero, never the old command
    assert np.all(cmd[-1] == 0.0)
    assert not Path(plan.out + ".part").exists()


def test_a_hung_controller_is_known_killed_replaced_and_its_trial_kept(
    runtime: Runtime, tmp_path: Path
) -> None:
    _ready(runtime)
    plan = _start(runtime, tmp_path)
    time.sleep(3.0)
    old = _pid(runtime, "controller")
    os.kill(old, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        seen_silent = None
        while time.monotonic() - t0 < HUNG_AFTER_S:
            if not runtime.processes()["controller"].get("answering", True):
                seen_silent = time.monotonic() - t0
                break
            time.sleep(0.02)
        assert seen_silent is not None, "a stopped controller still shows as answering"
        result = runtime.wait(HUNG_AFTER_S + 8.0)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(old, signal.SIGCONT)
    assert result is not None, "the runtime kept waiting on a hung controller"
    assert result.state is TrialState.FAULTED
    assert result.fault is not None and result.fault.startswith("controller_hung"), result.fault
    assert result.summary["fault_kind"] == "controller_hung"
    assert result.recording is not None and result.recording.exists()
    assert not Path(plan.out + ".part").exists()
    assert len(read_recording(result.recording)["/torque/command"]) > 100  # recovered
    # A fresh controller, and the next trial starts.
    _ready(runtime)
    assert _pid(runtime, "controller") != old
    plan2 = _start(runtime, tmp_path)
    time.sleep(1.0)
    assert runtime.stop().state is TrialState.COMPLETED
    assert Path(plan2.out).exists()


def test_stop_while_the_controller_is_stopped_answers_within_the_deadline(
    runtime: Runtime, tmp_path: Path
) -> None:
    _ready(runtime)
    _start(runtime, tmp_path)
    time.sleep(2.0)
    old = _pid(runtime, "controller")
    os.kill(old, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        result = runtime.stop()
        took = time.monotonic() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(old, signal.SIGCONT)
    assert result.state is TrialState.FAULTED and "controller_hung" in str(result.fault)
    assert took <= 10.0, took
    _ready(runtime)
    assert runtime.phase.value == "idle"


def test_a_stopped_adaptation_process_never_holds_the_loop(
    runtime: Runtime, tmp_path: Path
) -> None:
    _ready(runtime)
    plan = _start(runtime, tmp_path)
    time.sleep(3.0)
    _pause(_pid(runtime, "adaptation"), 3.0)
    time.sleep(4.0)
    assert runtime.wait(0.0) is None
    result = runtime.stop()
    assert result.state is TrialState.COMPLETED, result.fault
    assert result.summary["loop"]["stalls"]["count"] == 0 or (
        result.summary["loop"]["stalls"]["longest_ms"] < STALL_FAULT_S * 1e3
    )
    assert result.summary["adaptation"]["updates"] >= 1  # it went on once continued
    _, cmd, _ = _commands(Path(plan.out))
    assert np.abs(cmd).max() > 1.0


def test_a_long_adaptation_stall_leaves_the_loop_alone_and_its_stale_updates_are_dropped(
    runtime: Runtime, tmp_path: Path
) -> None:
    """SIGSTOP of the adaptation process for 10 s, then SIGCONT: the backlog it then
    answers is older than ``[adaptation] max_update_age_s``: dropped and counted (summary
    and recording), never applied, and the loop takes at most one message per side and
    tick, so the burst never reaches its deadlines."""
    max_age_s = runtime.cfg.adaptation.max_update_age_s
    _ready(runtime)
    plan = _start(runtime, tmp_path)
    time.sleep(3.0)
    _pause(_pid(runtime, "adaptation"), 10.0)
    time.sleep(5.0)
    assert runtime.wait(0.0) is None
    result = runtime.stop()
    assert result.state is TrialState.COMPLETED, result.fault
    adaptation = result.summary["adaptation"]
    assert adaptation["stale_dropped"] >= 1, adaptation
    assert adaptation["max_update_age_s"] == max_age_s
    # Every update applied was younger than the bound (latency: trigger to weights in use).
    assert adaptation["latency_ms"]["max"] <= max_age_s * 1e3 + 20.0, adaptation
    stalls = result.summary["loop"]["stalls"]
    assert stalls["count"] == 0 or stalls["longest_ms"] < STALL_FAULT_S * 1e3, stalls
    stats = read_recording(Path(plan.out))["/loop/stats"]
    assert max(m.get("stale_updates") or 0 for _, m in stats) >= 1
    assert all(
        m["latency_ms"] <= max_age_s * 1e3 + 20.0
        for _, m in read_recording(Path(plan.out))["/adaptation/update"]
    )


def test_the_outcome_is_handed_over_the_moment_the_controller_reports_it(
    runtime: Runtime, tmp_path: Path
) -> None:
    """``on_ending`` gets the trial's state, fault and summary before the final snapshot
    and the recording's checksum (``on_ended``): what the server keeps durably at once."""
    seen: list[tuple[str, Any]] = []
    runtime.on_ending = lambda r: seen.append(("ending", r))
    before, runtime.on_ended = runtime.on_ended, lambda r: seen.append(("ended", r))
    try:
        _ready(runtime)
        _start(runtime, tmp_path)
        time.sleep(2.0)
        result = runtime.stop()
    finally:
        runtime.on_ending, runtime.on_ended = None, before
    assert [kind for kind, _ in seen] == ["ending", "ended"], seen
    early = seen[0][1]
    assert early.trial_id == result.trial_id and early.state is result.state
    assert early.state is TrialState.COMPLETED and early.fault is None
    assert early.recording is None and early.summary["loop"]["ticks"] > 100
