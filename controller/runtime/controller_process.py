"""The controller process: loads the estimator once, then runs trial after trial.

Started (warm) by :class:`controller.runtime.runtime.Runtime`. Between trials it waits for a
:class:`~controller.core.messages.StartTrial`; for each it opens the bus the device link
named, builds the exoskeleton, the recorder and the 100 Hz :class:`ControlLoop`, runs
it until the trial's duration, the runtime's ``stop`` event (torque faded to zero),
the shared ``estop`` event (zero at once) or a fault, finishes the recording and reports
:class:`~controller.core.messages.TrialEnded` with the summary. Nothing of the simulator is
imported here: simulation is only a bus address and a flag that truth frames exist.

**Heartbeat.** From its first instant the process writes ``time.monotonic()`` into a
shared double every :data:`HEARTBEAT_PERIOD_S` (a thread of its own), and the loop writes
each tick's time into another: the runtime tells a stopped or hung process (SIGSTOP, a
deadlock) from a busy one within a few beats, and kills it.

**The supervisor's beat.** The other way round, the runtime writes its own time into a
shared double every 50 ms; while a trial runs, :func:`watch_supervisor` reads it. A
supervisor silent for longer than ``[control] supervisor_timeout_s`` (a server stopped
with SIGSTOP, or hung: its Stop, its E-STOP and its page unreachable) ends the trial:
torque faded to zero at the slew limit, the fault ``supervisor_lost``.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import can

from controller.control.gait_events import ContraFusion, KinematicHeelStrikeDetector
from controller.control.loop import ControlLoop, EventSource, LoopSpec
from controller.control.safety import torque_limit_nm
from controller.control.torque import TorqueProfiles
from controller.core.config import CanConfig, Config
from controller.core.faults import FaultKind
from controller.core.messages import (
    Flag,
    Ready,
    RecvQueue,
    SendQueue,
    Shutdown,
    StartTrial,
    TrialEnded,
    TrialPlan,
    TrialStarted,
    WorkerError,
)
from controller.core.summary import TrialSummary
from controller.core.tables import HeelStrikeSource
from controller.estimator.frozen import FrozenTCN, load_frozen_models
from controller.hardware.bringup import open_bus
from controller.hardware.continuity import BusKeeper, PositionContinuity
from controller.hardware.exo import CanExoskeleton
from controller.hardware.sensors import DEFAULT_TRUTH_ID
from controller.recording.recorder import Recorder, RecordingError, RecordingStats, trial_metadata
from controller.runtime import realtime
from controller.runtime.adaptation_link import ControllerLink
from controller.runtime.devices import describe_bus
from controller.runtime.workers import parent_alive

log = logging.getLogger(__name__)
SIDES = ("left", "right")
#: Stack of each thread the controller process starts. With the memory locked
#: (``[control] rt_lock_memory``) a thread's whole stack is resident; 2 MiB is ample for
#: the recorder, queue feeders and helpers (Python 3.11 frames do not grow the C stack).
THREAD_STACK_BYTES = 2 * 1024 * 1024
#: How often the controller process proves to the runtime that it runs.
HEARTBEAT_PERIOD_S = 0.05
#: How often the supervisor's beat is looked at during a trial.
SUPERVISOR_CHECK_S = 0.05


def start_heartbeat(beat: Any, period_s: float = HEARTBEAT_PERIOD_S) -> threading.Thread:
    """Write ``time.monotonic()`` into the shared double ``beat`` every ``period_s``, on a
    daemon thread, for the life of the process."""

    def run() -> None:
        k = 0
        while True:
            beat.value = time.monotonic()
            above = realtime.loop_priority()
            if above is not None and k % 10 == 0:
                # Threads started at normal priority run just below the loop (realtime.py).
                realtime.lift_workers(above)
            k += 1
            time.sleep(period_s)

    t = threading.Thread(target=run, name="heartbeat", daemon=True)
    t.start()
    _threads["heartbeat"] = t
    return t


#: Threads of this process that the loop's scheduling promotes above it.
_threads: dict[str, threading.Thread] = {}


def _promote_helpers(scheduling: realtime.Scheduling) -> None:
    """At SCHED_FIFO, the heartbeat runs one priority above the loop (on any core): a
    long tick never makes a healthy controller look silent."""
    if not scheduling.realtime:
        return
    beat = _threads.get("heartbeat")
    if beat is not None and beat.native_id is not None:
        realtime.promote_above(scheduling.priority, beat.native_id)


def rss_mb(pid: int | None = None, field: str = "VmRSS") -> float | None:
    """Resident memory of a process (``VmLck``: its locked part), from /proc (None where
    unavailable)."""
    try:
        status = Path(f"/proc/{pid or os.getpid()}/status").read_text()
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith(f"{field}:"):
            return round(int(line.split()[1]) / 1024.0, 1)
    return None


def load_estimators(cfg: Config) -> list[FrozenTCN]:
    """The two sides' estimators, exported arrays loaded with NumPy (never torch)."""
    return load_frozen_models(cfg.resolve(cfg.paths.models_dir), expect=cfg.estimator)


def serve_controller(
    cfg: Config,
    commands: RecvQueue,
    events: SendQueue,
    link_address: str,
    telemetry: SendQueue,
    stop: Flag,
    estop: Flag,
    parent_pid: int,
    tick_clock: Any | None = None,
    speed: Any | None = None,
    supervisor: Any | None = None,
) -> None:
    """Serve trials until :class:`Shutdown` (or the parent's death). ``supervisor``: the
    shared double the runtime beats (None: not watched)."""
    t0 = time.monotonic()
    # The adaptation process connects here (controller.runtime.adaptation_link): the
    # loop's jobs and updates never cross the runtime's process.
    link = ControllerLink(link_address)
    models = load_estimators(cfg)
    profiles = TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), torque_limit_nm(cfg))
    # Real-time service for this thread (the loop's) and every thread it starts later;
    # models loaded first, so mlockall's MCL_CURRENT covers them.
    scheduling = realtime.apply_for(cfg.control)
    _promote_helpers(scheduling)
    print(f"hipexo controller (pid {os.getpid()}): loop at {scheduling.line()}", file=sys.stderr)
    events.put(Ready("controller", os.getpid(), (time.monotonic() - t0) * 1e3))
    # The bus stays open between trials, its motors asked, so that a trial can start
    # while the patient walks (controller.hardware.continuity).
    keeper = BusKeeper(cfg)
    while True:
        if not parent_alive(parent_pid):
            keeper.close()
            link.close()
            return
        try:
            cmd = commands.get(timeout=0.2)
        except queue.Empty:
            continue
        if isinstance(cmd, Shutdown):
            keeper.close()
            link.close()
            return
        if not isinstance(cmd, StartTrial):
            continue
        plan = cmd.plan
        link.drain()  # nothing of an earlier trial
        try:
            summary = run_plan(
                cfg,
                cmd,
                models,
                profiles,
                link.jobs,
                link.results,
                telemetry,
                stop,
                estop,
                events,
                parent_pid,
                tick_clock,
                keeper=keeper,
                speed=speed,
                supervisor=supervisor,
            )
            summary["loop"]["scheduling"] = scheduling_now(scheduling)
            summary["start"]["scheduling"] = scheduling.line()
        except Exception as exc:
            log.exception("trial %s failed to run", plan.trial_id)
            events.put(WorkerError("controller", str(exc), plan.trial_id))
            continue
        kind = summary.get("fault_kind")
        events.put(
            TrialEnded(
                plan.trial_id,
                summary,
                summary.get("fault"),
                FaultKind(kind) if kind is not None else None,
            )
        )


def run_plan(
    cfg: Config,
    cmd: StartTrial,
    models: list[FrozenTCN],
    profiles: TorqueProfiles,
    jobs: SendQueue,
    results: RecvQueue,
    telemetry: SendQueue,
    stop: Flag,
    estop: Flag,
    events: SendQueue,
    parent_pid: int | None,
    tick_clock: Any | None = None,
    *,
    keeper: BusKeeper | None = None,
    speed: Any | None = None,
    supervisor: Any | None = None,
) -> TrialSummary:
    """One trial on this process's warm models; the summary. ``keeper``: the bus kept
    between trials (None: open and close the bus for this trial); ``supervisor``: the
    runtime's beat (None: not watched)."""
    plan = cmd.plan
    if plan.bus is None:
        raise ValueError("the trial's plan names no bus (the runtime sets it)")
    bus_cfg: CanConfig = plan.bus
    has_truth = plan.has_truth
    out = Path(plan.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t_begin = time.monotonic()
    timing: dict[str, float] = {"queued_ms": round((t_begin - cmd.requested_at) * 1e3, 1)}
    continuity: PositionContinuity | None = None
    if not plan.keep_bus:
        keeper = None  # a device that ends with the trial: its bus is closed with it
    if keeper is not None:
        bus, continuity = keeper.take(bus_cfg)
    else:
        bus = open_bus(bus_cfg, timeout_s=5.0)
    timing["bus_open_ms"] = round((time.monotonic() - t_begin) * 1e3, 1)
    exo: CanExoskeleton | None = None

    def give_back() -> None:
        if keeper is not None:
            keeper.give_back(bus, lost=exo.bus_lost if exo is not None else None)

    def after_stop() -> None:
        assert exo is not None
        exo.exit()
        give_back()  # the motors are asked again from the moment torque is zero

    try:
        exo = make_exoskeleton(bus, cfg, plan, has_truth, continuity)
        recorder = _open_recorder(cfg, plan, out, bus_cfg)
        loop = _build_loop(
            cfg,
            cmd,
            exo,
            models,
            profiles,
            recorder,
            jobs=jobs,
            results=results,
            telemetry=telemetry,
            estop=estop,
            events=events,
            parent_pid=parent_pid,
            tick_clock=tick_clock,
            speed=speed,
        )
        summary, stats, sealed = _run_loop(
            cfg, loop, exo, recorder, stop, estop, keeper, timing, t_begin, after_stop, supervisor
        )
    finally:
        if keeper is None:
            bus.shutdown()
        else:
            give_back()
    assert exo is not None
    return _complete_summary(summary, plan, exo, timing, stats, sealed)


def _open_recorder(cfg: Config, plan: TrialPlan, out: Path, bus_cfg: CanConfig) -> Recorder:
    """The trial's recorder, started, with the trial's metadata."""
    recorder = Recorder(
        out,
        trial_metadata(
            subject_code=plan.subject_code,
            session_id=plan.session_id,
            trial_id=plan.trial_id,
            config=json.dumps(
                {
                    "trial": _plan_json(plan),
                    "control": asdict(cfg.control),
                    "adaptation": asdict(cfg.adaptation),
                }
            ),
            zero_offsets_deg=json.dumps(list(plan.zero_offsets_deg)),
            assist=str(plan.spec.assist).lower(),
            heel_strikes=plan.heel_strikes.value,
            device=describe_bus(bus_cfg),
        ),
    )
    recorder.start()
    return recorder


def _build_loop(
    cfg: Config,
    cmd: StartTrial,
    exo: CanExoskeleton,
    models: list[FrozenTCN],
    profiles: TorqueProfiles,
    recorder: Recorder,
    *,
    jobs: SendQueue,
    results: RecvQueue,
    telemetry: SendQueue,
    estop: Flag,
    events: SendQueue,
    parent_pid: int | None,
    tick_clock: Any | None,
    speed: Any | None = None,
) -> ControlLoop:
    """The trial's 100 Hz loop on ``exo``: its heel-strike detectors, its spec, the
    adaptation queues when it adapts, and the plan's initial heads."""
    plan = cmd.plan
    detectors: list[EventSource] | None = None
    if plan.heel_strikes is HeelStrikeSource.KINEMATIC:
        detectors = [KinematicHeelStrikeDetector(cfg.control.rate_hz) for _ in SIDES]
    spec = LoopSpec(
        plan.spec,
        plan.duration_s,
        task_label=f"{plan.spec.task} {plan.spec.speed_mps:.1f}",
        zero_offsets_deg=plan.zero_offsets_deg,
        trial_id=plan.trial_id,
        label_offset_fraction=label_offset(cfg, plan),
        label_contra_fusion=label_fusion(cfg, plan),
    )

    def first_tick(at: float) -> None:
        events.put(TrialStarted(plan.trial_id, round((at - cmd.requested_at) * 1e3, 1)))

    loop = ControlLoop(
        cfg,
        spec,
        exo,
        models,
        profiles,
        adapt_jobs=jobs if plan.spec.adapt else None,
        adapt_results=results if plan.spec.adapt else None,
        recorder=recorder,
        detectors=detectors,
        estop=estop,
        telemetry=telemetry,
        parent_pid=parent_pid,
        on_first_tick=first_tick,
        tick_clock=tick_clock,
        speed=speed,
    )
    if plan.initial_heads:
        for est, (w, b) in zip(loop.estimators, plan.initial_heads, strict=True):
            est.set_head(w, b)
    return loop


def _run_loop(
    cfg: Config,
    loop: ControlLoop,
    exo: CanExoskeleton,
    recorder: Recorder,
    stop: Flag,
    estop: Flag,
    keeper: BusKeeper | None,
    timing: dict[str, float],
    t_begin: float,
    after_stop: Callable[[], None],
    supervisor: Any | None = None,
) -> tuple[TrialSummary, RecordingStats, str | None]:
    """Enable the motors and run ``loop`` to its end (or, e-stopped before it began, not
    at all); the loop's summary and the closed recording's stats. ``timing`` gets the
    start's milestones (ms since ``t_begin``)."""
    enabled = False
    done = threading.Event()
    threading.Thread(
        target=_relay_estop, args=(estop, exo, done), name="estop", daemon=True
    ).start()
    if supervisor is not None:
        threading.Thread(
            target=watch_supervisor,
            args=(supervisor, cfg.control.supervisor_timeout_s, loop, done),
            name="supervisor-watch",
            daemon=True,
        ).start()
    try:
        if not estop.is_set():
            timing["ready_to_enable_ms"] = round((time.monotonic() - t_begin) * 1e3, 1)
            if keeper is not None:
                keeper.hold()
            with frozen_heap():  # collected before the motors are enabled
                exo.enter()  # zero command first, then MIT mode (no kick)
                enabled = True
                timing["enabled_ms"] = round((time.monotonic() - t_begin) * 1e3, 1)
                summary = run_guarded(
                    loop,
                    stop,
                    cfg.control.runaway_limit_s,
                    estop_exo=exo.estop,
                    after_stop=after_stop,
                )
        else:
            summary = loop.summary()
            summary["fault"] = "e-stop"
            summary["fault_kind"] = FaultKind.ESTOP.value
            summary["never_enabled"] = True
    finally:
        done.set()
        if enabled and exo.enabled:
            exo.exit()
        stats, sealed = _close_recording(recorder)
    return summary, stats, sealed


def _complete_summary(
    summary: TrialSummary,
    plan: TrialPlan,
    exo: CanExoskeleton,
    timing: dict[str, float],
    stats: RecordingStats,
    sealed: str | None,
) -> TrialSummary:
    """The loop's summary with the start's timing, the recording, the device's
    unknown frames and faults, the plan and the process; a recording that failed after
    the loop ended is the trial's storage fault."""
    summary["start"] = timing
    summary["memory_mb"] = {"controller": rss_mb(), "controller_locked": rss_mb(field="VmLck")}
    summary["recording"] = {
        "path": str(stats.path),
        "messages": stats.total_messages,
        "dropped": stats.dropped,
        "bytes": stats.bytes,
        "failure": stats.failure or sealed,
    }
    failure = stats.failure or sealed
    if failure and not summary.get("fault"):
        # The loop had ended when the disk failed (its last flush, the footer).
        summary["fault"] = f"storage: the recording could not be written ({failure})"
        summary["fault_kind"] = FaultKind.STORAGE.value
    summary["unknown_frames_seen"] = exo.unknown_frames
    summary["unknown_frames"] = exo.unknown_frames_by_id()
    summary["posture_checked"] = exo.posture_checked
    summary["device_faults"] = [
        {"fault": str(f.fault), "detail": f.detail, "side": f.side} for f in exo.fault_log
    ]
    summary["trial"] = _plan_json(plan)
    summary["process"] = {
        "pid": os.getpid(),
        "simulator_loaded": sorted(m for m in sys.modules if m.startswith("controller.sim")),
        "torch_loaded": "torch" in sys.modules,
        "scipy_loaded": "scipy" in sys.modules,
    }
    return summary


def _close_recording(recorder: Recorder) -> tuple[RecordingStats, str | None]:
    """The recorder's stats; a recording that could not even be sealed (its ``.part``
    stays for the runtime to recover) is a storage failure, never a lost summary."""
    try:
        return recorder.close(), None
    except RecordingError as exc:
        log.error("%s", exc)
        return recorder.stats_now(), str(exc)


def scheduling_now(applied: realtime.Scheduling) -> dict[str, Any]:
    """The loop thread's scheduling read back now, with what was asked and why not."""
    got = realtime.observe(0)
    return {**got.as_dict(), "requested": applied.requested, "reason": applied.reason}


def run_guarded(
    loop: ControlLoop,
    stop: Flag,
    limit_s: float,
    *,
    estop_exo: Callable[[], None],
    after_stop: Callable[[], None],
) -> TrialSummary:
    """``loop.run`` under the runaway guard (controller/runtime/realtime.py): a loop that has not
    slept for ``limit_s`` gets zero torque latched, loses the real-time policy and ends
    with the fault ``runaway``. Call it inside :func:`frozen_heap`."""

    def trip(why: str) -> None:
        estop_exo()
        loop.fault_from_outside(why)

    guard = realtime.RunawayGuard(limit_s, trip).start()
    loop.waiter.on_sleep = guard.slept
    try:
        summary = loop.run(stop, after_stop=after_stop)
    finally:
        report = guard.stop()
        loop.waiter.on_sleep = None
    summary["loop"]["runaway_guard"] = report
    return summary


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """A full garbage collection, then the heap frozen and automatic collection off
    until the trial ends: the objects that exist now (models, buffers, allocated before
    the first tick) are never scanned again, and no collection starts inside a tick (nor
    in another thread of the process, holding the interpreter the loop waits for): the
    loop collects between ticks, where it has slack (``ControlLoop.run``).

    Entered *before* the motors are enabled: the full collection took ~45 ms with the
    controller's modules and models loaded (more with a trial's objects on a busy host),
    and done between the enable and the first tick it left the motors without a command
    past their 50 ms watchdog at every trial's start (a watchdog trip in every summary)."""
    gc.collect()
    gc.freeze()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        gc.unfreeze()


def make_exoskeleton(
    bus: can.BusABC,
    cfg: Config,
    plan: TrialPlan,
    has_truth: bool,
    continuity: PositionContinuity | None = None,
) -> CanExoskeleton:
    """The exoskeleton on ``bus``, wired as the config says, with the trial's heel-strike
    source, the visit's standing zero and the motors' position history."""
    source = plan.heel_strikes.config_name
    trial_cfg = replace(cfg, heel_strikes=replace(cfg.heel_strikes, source=source))
    exo = CanExoskeleton.from_config(
        bus, trial_cfg, truth_id=DEFAULT_TRUTH_ID if has_truth else None, continuity=continuity
    )
    exo.standing_zero_deg = plan.zero_offsets_deg
    exo.visit = plan.session_id
    return exo


def label_offset(cfg: Config, plan: TrialPlan) -> float | tuple[float, float] | None:
    """The heel-strike offset for kinematic labels (None for foot sensors): the
    subject's stored per-task calibration per side, else the able-bodied one."""
    if plan.heel_strikes is not HeelStrikeSource.KINEMATIC:
        return None
    if plan.heel_strike_calibration is not None:
        return plan.heel_strike_calibration
    from controller.control.gait_events import load_heel_strike_offset

    return load_heel_strike_offset(cfg.resolve(cfg.paths.models_dir) / "heel_strike_offset.json")


def label_fusion(cfg: Config, plan: TrialPlan) -> ContraFusion | None:
    """The contralateral fusion of kinematic labels, fitted on able-bodied data beside
    the offset (the evaluation's ``kinematic`` source labels with the same); None for
    foot sensors and for a subject's stored per-task calibration (it fits the flexion
    maximum alone, as ``kinematic-calibrated`` is evaluated)."""
    if plan.heel_strikes is not HeelStrikeSource.KINEMATIC:
        return None
    if plan.heel_strike_calibration is not None or not cfg.heel_strikes.contralateral_fusion:
        return None
    from controller.control.gait_events import load_contra_fusion

    return load_contra_fusion(cfg.resolve(cfg.paths.models_dir) / "heel_strike_offset.json")


def _relay_estop(estop: Flag, exo: CanExoskeleton, done: threading.Event) -> None:
    """The moment the E-STOP is pressed, latch the exoskeleton at zero torque - without
    waiting for the loop's next tick, nor for the loop to give up its core: at SCHED_FIFO
    this thread runs one priority above the loop."""
    above = realtime.loop_priority()
    if above is not None:
        realtime.promote_above(above)
    while not done.is_set():
        if estop.wait(0.05):
            exo.estop()
            return


def watch_supervisor(
    beat: Any, timeout_s: float, loop: ControlLoop, done: threading.Event
) -> float | None:
    """Until ``done``: a supervisor whose beat (``beat.value``, its ``time.monotonic()``)
    is older than ``timeout_s`` ends the trial ``supervisor_lost``, its torque faded to
    zero; how long it had been silent (None: it never was).

    A watch that was itself held up (a host stall stops every process) judges only after
    the supervisor has had a beat's time to answer: a stalled host is the stall checks'
    business, not a lost server."""
    last = time.monotonic()
    judge_from = last
    while not done.wait(SUPERVISOR_CHECK_S):
        now = time.monotonic()
        if now - last > 3 * SUPERVISOR_CHECK_S:
            judge_from = now + 2 * SUPERVISOR_CHECK_S
        last = now
        silent_s = now - float(beat.value)
        if now < judge_from or silent_s <= timeout_s:
            continue
        loop.fault_from_outside(
            f"supervisor_lost: the server stopped answering (silent for {silent_s * 1e3:.0f} "
            f"ms, over [control] supervisor_timeout_s = {timeout_s:g} s): its Stop and "
            "E-STOP could not be reached, so the torque was faded to zero",
            FaultKind.SUPERVISOR_LOST,
            fade=True,
        )
        log.error("the supervisor has been silent for %.0f ms: trial ended", silent_s * 1e3)
        return silent_s
    return None


def _plan_json(plan: TrialPlan) -> dict[str, Any]:
    return {
        "trial_id": plan.trial_id,
        **plan.spec.record(),
        "method": plan.method,
        "duration_s": plan.duration_s,
        "subject_code": plan.subject_code,
        "session_id": plan.session_id,
        "zero_offsets_deg": list(plan.zero_offsets_deg),
        "population": plan.population,
        "subject_seed": plan.subject_seed,
        "seed": plan.seed,
    }
