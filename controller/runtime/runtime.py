"""The runtime: starts, watches and ends the processes of trials, for every caller.

``hipexo trial``, ``hipexo soak``, ``hipexo bench`` and the clinic server's supervisor
all drive trials through one :class:`Runtime`::

    Runtime (caller's process)                       controller process (warm)
      device link ── prepares the bus ─────────►       waits for StartTrial; per trial:
      start / stop / estop / clear / snapshot          bus, exoskeleton, recorder, 100 Hz loop
      control, snapshots ──────────────────────►       adaptation process (warm) ◄─┐
      telemetry thread ◄── TelemetryBatch               Algorithm 1, one per side      │
                                  controller ◄── AdaptationJob / HeadUpdate ───────────┘
                                  (adaptation link: a socket of the controller's own)

**Warm.** The controller and adaptation processes are started (and load their models)
once, when the runtime opens; a trial start sends them a message. A trial therefore
starts in well under a second instead of paying interpreter start-up and model loading.

**States.** ``idle -> starting -> running -> stopping -> idle`` (:class:`RuntimePhase`).
One trial at a time: :meth:`reserve` is the only way in, and a second caller is refused
at once (:class:`RuntimeBusy`) rather than queued behind the first. The transitions are
:class:`controller.runtime.trial_phases.TrialPhases`; the relay threads (snapshot replies,
telemetry, the canary) are in :mod:`controller.runtime.relays`; an update never crosses
this process (:mod:`controller.runtime.adaptation_link`); the processes are
spawned, waited for and ended by :class:`controller.runtime.workers.WorkerProcess`.

**E-STOP always wins.** :meth:`estop` sets a latch and an event shared with the
controller process and returns at once; it never waits for a lock held by a start or a
stop. The controller checks the event before it enables the motors and on every tick
(also while fading out at a stop): torque goes to zero at once, the trial ends
``aborted``. While latched, :meth:`reserve` refuses (:class:`EStopLatched`) until
:meth:`clear_estop`. A new trial starts from a new torque guard at zero, so nothing of an
earlier command is ever released.

**Faults.** A controller process that dies: the motors' CAN watchdog zeroes torque; the
trial ends ``faulted`` and a fresh controller process is started (at a new link address,
which the next :class:`ResetAdaptation` gives the adaptation process). An adaptation
process that dies is replaced on fresh queues, connects to the controller's link, and is
restored from the latest snapshot; the loop keeps its weights and deadlines meanwhile.

**Heartbeat.** The controller process beats every 50 ms and its loop stamps every tick
(shared doubles, no lock). A controller silent for :data:`SILENT_AFTER_S` is known (status
``answering: false``); silent past ``[control] stall_fault_s`` it is hung: SIGTERM, then
SIGKILL after ``workers.KILL_GRACE_S``, the trial ends ``faulted`` (``controller_hung``) with
its recording recovered, and a fresh controller is started. The flags the runtime shares
with its controllers (stop, E-STOP) take no lock either, so a process stopped or killed in
the middle of reading one can never block a Stop or an E-STOP. Stop answers within
:data:`STOP_TIMEOUT_S` plus the kill; a start gives up after :data:`START_TIMEOUT_S`.
The other way round, the runtime beats its controller (a thread of its own, every 50 ms):
a controller whose supervisor has been silent for ``[control] supervisor_timeout_s`` (this
process stopped or hung) fades its trial's torque to zero and ends it ``supervisor_lost``.

**Watchdog trips.** Each motor watchdog trip (reported by the simulated motors; inferred
from the loop's gaps on a real bus) is counted in ``summary["device"]["watchdog_trips"]``
and raised in :attr:`Runtime.faults` when it happens.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import queue
import shutil
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from multiprocessing.context import BaseContext
from pathlib import Path
from typing import Any, TypeVar

from controller.core.config import Config
from controller.core.faults import FaultKind, RuntimeFault
from controller.core.messages import (
    Ready,
    ResetAdaptation,
    RuntimePhase,
    Shutdown,
    SnapshotReply,
    SnapshotRequest,
    StartTrial,
    TelemetryBatch,
    TrialEnded,
    TrialPlan,
    TrialStarted,
    TrialState,
    WorkerError,
)
from controller.core.spec import TrialSpec
from controller.core.summary import TrialSummary
from controller.core.tasks import Task
from controller.runtime.canary import CanaryMonitor, CanaryProcess
from controller.runtime.devices import (
    Connection,
    DeviceLink,
    DeviceUnavailable,
    describe_bus,
    make_device,
)
from controller.runtime.realtime import observed_scheduling
from controller.runtime.relays import (
    TRIP_BANNER_EVERY_S,
    AdaptationRelay,
    TelemetryRelay,
    receive,
    relay_canary,
)
from controller.runtime.trial_phases import (
    EStopLatched,
    NotRunning,
    RuntimeBusy,
    RuntimeError_,
    TrialPhases,
)
from controller.runtime.workers import (
    Heartbeat,
    NotReady,
    SharedFlag,
    WorkerProcess,
    ignore_stop_signals,
)

__all__ = [
    "EStopLatched",
    "NotRunning",
    "Runtime",
    "RuntimeBusy",
    "RuntimeError_",
    "StartFailed",
    "TrialResult",
]

log = logging.getLogger(__name__)
T = TypeVar("T")

#: What a bring-up step (zeroing, the direction check) asks of the simulated device: the
#: patient standing in level-ground shoes, nothing adapted.
BRING_UP_SPEC = TrialSpec(Task.LG, 1.0, adapt=False)

#: How long a start may take before it is given up (bus absent, motor silent, ...).
START_TIMEOUT_S = 10.0
#: How long Stop waits for the controller to end the trial before it kills it (the
#: runtime never stays ``stopping`` for more than about 10 s).
STOP_TIMEOUT_S = 7.0
#: A controller whose heartbeat is this old is known not to answer (it beats every 50 ms).
SILENT_AFTER_S = 0.2
#: A controller process silent this long is killed as hung (it is known as silent, and
#: shown, after SILENT_AFTER_S). Host stalls of a few hundred ms happen on a loaded
#: computer; the loop's own stall check already faults the trial and zeroes the torque.
HUNG_AFTER_S = 2.0
#: How often the supervising thread looks at the processes.
SUPERVISE_PERIOD_S = 0.05
#: How long a warm worker may take to load its models.
READY_TIMEOUT_S = 120.0
#: A periodic snapshot of the adaptation state: what a restarted adaptation resumes from.
SNAPSHOT_EVERY_S = 20.0


class StartFailed(RuntimeError_):
    """A trial could not start; nothing was left running."""


@dataclass
class TrialResult:
    """How a trial ended, as the caller stores it."""

    trial_id: int
    state: TrialState
    summary: TrialSummary
    recording: Path | None
    snapshots: tuple[bytes, bytes] | None
    bins: tuple[int, int]
    fault: str | None = None


@dataclass
class _Proc:
    name: str
    process: Any = None
    restarts: int = 0
    #: The controller's heartbeat and latest tick (time.monotonic(), shared doubles).
    beat: Heartbeat | None = None
    tick: Any = None
    silent_since: float | None = None

    def status(self) -> dict[str, Any]:
        p = self.process
        out: dict[str, Any] = {
            "pid": p.pid if p is not None else None,
            "alive": bool(p is not None and p.is_alive()),
            "restarts": self.restarts,
        }
        if self.beat is not None:
            silent_ms = max(0.0, self.beat.silent_s() * 1e3)
            out["answering"] = out["alive"] and silent_ms < SILENT_AFTER_S * 1e3
            out["silent_ms"] = round(silent_ms, 1)
        return out


@dataclass
class _Trial:
    plan: TrialPlan
    requested_at: float
    snapshots: tuple[bytes, bytes] | None
    started_at: float | None = None
    first_tick_ms: float | None = None
    ending: str | None = None  # stop | estop | fault | done
    ended: threading.Event = field(default_factory=threading.Event)
    result: TrialResult | None = None
    latest_snapshot: tuple[bytes, bytes] | None = None
    connection: Connection | None = None
    prepare_ms: float | None = None
    #: Set once the trial's final state is decided (see Runtime._on_trial_ended).
    decided: bool = False
    #: Set by the first of the threads that end the trial (the others leave it).
    finishing: bool = False
    #: Why the runtime killed the trial's controller as hung (None: it did not).
    hung: str | None = None
    #: Motor watchdog trips seen during the trial (device reports, or the loop's gaps).
    watchdog_trips: int = 0
    trip_banner_at: float = -math.inf
    stall_banner_at: float = -math.inf
    loop_stalls_seen: int = 0


# --- the worker processes ----------------------------------------------------------------
def _controller_main(
    cfg: Config,
    commands: Any,
    events: Any,
    link: str,
    telemetry: Any,
    stop: Any,
    estop: Any,
    parent_pid: int,
    beat: Any,
    tick: Any,
    speed: Any = None,
    supervisor: Any = None,
) -> None:
    ignore_stop_signals()  # the runtime decides when we stop
    from controller.runtime.controller_process import (
        THREAD_STACK_BYTES,
        serve_controller,
        start_heartbeat,
    )

    # mlockall (real-time service) makes every thread's whole stack resident: at the
    # default 8 MiB, the controller's eight threads held 64 MB of locked memory.
    threading.stack_size(THREAD_STACK_BYTES)
    start_heartbeat(beat)
    serve_controller(
        cfg,
        commands,
        events,
        link,
        telemetry,
        stop,
        estop,
        parent_pid,
        tick_clock=tick,
        speed=speed,
        supervisor=supervisor,
    )


def _adaptation_main(cfg: Config, control: Any, link: str, replies: Any, parent_pid: int) -> None:
    ignore_stop_signals()  # the runtime decides when we stop
    from controller.runtime.adaptation_link import AdaptationLink
    from controller.runtime.adaptation_process import serve_adaptation

    jobs = AdaptationLink(link)
    serve_adaptation(cfg, control, jobs, jobs, replies, parent_pid, own_process=True)


def miss_causes(
    deadlines_s: list[float], causes: list[str], monitor: CanaryMonitor | None
) -> dict[str, int]:
    """Cause -> count of the loop's missed deadlines: the loop's own account of each
    (``controller.control.loop.MISS_CAUSES``) judged against the canary in the same
    moments: a late wake-up or a long tick while the canary was late too is the host's
    (``host``); a late wake-up while the canary was on time is the loop's process
    (``gil_wait``: another of its threads held the interpreter); with no canary
    watching, a late wake-up stays ``wake``."""
    out: dict[str, int] = {}
    for deadline, cause in zip(deadlines_s, causes, strict=False):
        if monitor is not None and cause in ("wake", "compute"):
            if monitor.explained(deadline):
                cause = "host"
            elif cause == "wake" and monitor.covered(deadline):
                cause = "gil_wait"
        out[cause] = out.get(cause, 0) + 1
    return out


def _fault_timing(device_report: dict[str, Any]) -> dict[str, Any]:
    """How long after the last command the motors zeroed torque (their CAN watchdog)."""
    trips = device_report.get("watchdog_timeouts") or []
    if not trips:
        return {"torque_zero_ms": None, "motors": 0}
    worst = max(float(e.get("since_last_command_ms", float("nan"))) for e in trips)
    return {"torque_zero_ms": round(worst, 1), "motors": len(trips)}


def _recover_recording(out: Path) -> None:
    """A controller that died left ``out.part``: recover what it holds into ``out``."""
    from controller.recording.recorder import part_path, recover

    part = part_path(out)
    if out.exists() or not part.exists():
        return
    report = recover(part)
    part.unlink(missing_ok=True)
    log.warning("recovered %s: %s", out, report.describe())


def _decide(estopped: bool, msg: TrialEnded) -> tuple[TrialState, str | None]:
    """A trial's final state and fault from its controller's report: an E-STOP makes it
    aborted, a fault (other than the E-STOP's) faulted."""
    if estopped:
        return TrialState.ABORTED, "e-stop"
    if msg.fault is not None and msg.fault_kind is not FaultKind.ESTOP:
        return TrialState.FAULTED, msg.fault
    return TrialState.COMPLETED, None


def _drain(q: Any) -> None:
    with contextlib.suppress(Exception):
        while True:
            q.get_nowait()


class Runtime:
    """One exoskeleton, one trial at a time; see the module docstring."""

    def __init__(
        self,
        cfg: Config,
        *,
        device: DeviceLink | None = None,
        on_ended: Callable[[TrialResult], None] | None = None,
        on_telemetry: Callable[[TelemetryBatch], None] | None = None,
        on_ending: Callable[[TrialResult], None] | None = None,
        adaptation: bool = True,
        ctx: BaseContext | None = None,
    ) -> None:
        self.cfg = cfg
        self.device = device if device is not None else make_device(cfg)
        self.on_ended = on_ended
        #: Called with the trial's outcome the moment its controller reports it (state,
        #: fault, summary; the latest periodic snapshot; no recording yet), before the
        #: final snapshot and the device's report: what the caller keeps durably, so that
        #: a server killed while a trial ends loses neither (see :meth:`_on_trial_ended`).
        self.on_ending = on_ending
        self.on_telemetry = on_telemetry
        self.with_adaptation = adaptation
        self.ctx = ctx or multiprocessing.get_context("spawn")
        #: Guards the current processes and their queues (the phases have their own).
        self._lock = threading.Lock()
        #: Held only to decide a trial's final state against a concurrent E-STOP.
        self._end_lock = threading.Lock()
        self._phases: TrialPhases[_Trial] = TrialPhases()
        self._closing = threading.Event()
        self.controller = _Proc("controller")
        self.adaptation = _Proc("adaptation")
        self._threads: list[threading.Thread] = []
        self.telemetry: deque[TelemetryBatch] = deque(maxlen=600)
        self.faults: deque[RuntimeFault] = deque(maxlen=50)
        self.last_result: TrialResult | None = None
        self.load_ms: dict[str, float] = {}
        ctx_ = self.ctx
        # Created once, shared by every warm controller process this runtime starts.
        self._estop = SharedFlag(ctx_)
        self._stop = SharedFlag(ctx_)
        #: The belt speed the running trial's profile scales with (set at each start; a
        #: clinician may change it mid-trial, :meth:`set_speed`).
        self._speed = ctx_.RawValue("d", 0.0)
        #: This runtime's beat, watched by its controllers during a trial (see
        #: :meth:`_beat_controller`): written from the start, so a first trial never
        #: reads a beat of zero.
        self._supervisor_beat: Any = ctx_.RawValue("d", time.monotonic())
        # The controller's adaptation queues: new with each controller process; the
        # relay threads forward them to whichever adaptation process is current.
        self._relay = AdaptationRelay(self._closing, self._on_snapshot)
        #: Where each controller process listens for the adaptation process (a new
        #: address per controller process: controller.runtime.adaptation_link).
        self._link_dir = tempfile.mkdtemp(prefix="hipexo-link-")
        self._link_n = 0
        self.link_address = ""
        self._telemetry = TelemetryRelay(
            self._closing, lambda: self._phases.trial, self.telemetry, self.faults, on_telemetry
        )
        self._open_done = threading.Event()
        self._commands: Any = None
        self._events: Any = None
        self._canary: CanaryProcess | None = None
        #: The canary's ticks during the current trial, to judge its missed deadlines.
        self._trial_canary: CanaryMonitor | None = None

    # --- life cycle ---------------------------------------------------------------------
    def open(self) -> None:
        """Start the warm processes and wait until their models are loaded; a
        :meth:`close` meanwhile (a server stopped while it loads) makes it give up at
        once (:class:`StartFailed`)."""
        try:
            self._open()
        finally:
            self._open_done.set()

    def _open(self) -> None:
        if self._closing.is_set():
            raise StartFailed("the runtime is closing")
        self.device.open()
        try:
            rt = (self.cfg.control.rt_policy, self.cfg.control.rt_priority)
            self._canary = CanaryProcess(rt=rt).start(wait_s=30.0)
        except (OSError, RuntimeError):
            log.exception("no canary: missed deadlines cannot be told from the host's")
            self._canary = None
        self._start_controller()
        if self.with_adaptation:
            self._start_adaptation(None, "manifold_replay")
        for target, name in (
            (self._watch_controller, "runtime-controller"),
            (self._relay.run_replies, "runtime-replies"),
            (self._telemetry.run, "runtime-telemetry"),
            (lambda: relay_canary(self._closing, self._canary_now), "runtime-canary"),
            (self._supervise, "runtime-supervise"),
            (self._heartbeat, "runtime-heartbeat"),
            (self._beat_controller, "runtime-beat"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """End any trial (faded to zero), then the processes. Also while :meth:`open` is
        still loading: it gives up, and its processes are ended."""
        trial = self._phases.trial
        if trial is not None and trial.ending is None:
            with contextlib.suppress(RuntimeError_):
                self.stop()
        self._closing.set()
        # A loading process is ended by open() itself within a poll (0.2 s).
        self._open_done.wait(5.0)
        if self._commands is not None:
            with contextlib.suppress(Exception):
                self._commands.put_nowait(Shutdown())
        control = self._relay.control()
        if control is not None:
            with contextlib.suppress(Exception):
                control.put_nowait(Shutdown())
        for info in (self.controller, self.adaptation):
            p = info.process
            if p is not None:
                p.stop(None, 5.0)
        for t in self._threads:
            t.join(2.0)
        if self._canary is not None:
            self._canary.stop()
        self.device.close()
        shutil.rmtree(self._link_dir, ignore_errors=True)

    def __enter__(self) -> Runtime:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start_controller(self) -> None:
        ctx = self.ctx
        commands, events, telemetry = ctx.Queue(maxsize=8), ctx.Queue(), ctx.Queue(maxsize=200)
        self._link_n += 1
        link = os.path.join(self._link_dir, f"controller-{self._link_n}.sock")
        beat = Heartbeat(ctx)
        tick = ctx.RawValue("d", 0.0)
        t0 = time.monotonic()
        proc = WorkerProcess(
            ctx,
            _controller_main,
            (
                self.cfg,
                commands,
                events,
                link,
                telemetry,
                self._stop,
                self._estop,
                os.getpid(),
                beat.value,
                tick,
                self._speed,
                self._supervisor_beat,
            ),
            "hipexo-controller",
        ).start()
        self._wait_ready(events, proc, "controller")
        self.load_ms["controller"] = round((time.monotonic() - t0) * 1e3, 1)
        self._commands, self._events, self._telemetry.source = commands, events, telemetry
        self.link_address = link
        with self._lock:
            self.controller.beat, self.controller.tick = beat, tick
            self.controller.silent_since = None
            self.controller.process = proc

    def _start_adaptation(self, snapshots: tuple[bytes, bytes] | None, method: str) -> None:
        ctx = self.ctx
        control, replies = ctx.Queue(maxsize=8), ctx.Queue(maxsize=8)
        t0 = time.monotonic()
        proc = WorkerProcess(
            ctx,
            _adaptation_main,
            (self.cfg, control, self.link_address, replies, os.getpid()),
            "hipexo-adaptation",
        ).start()
        self._wait_ready(replies, proc, "adaptation")
        self.load_ms["adaptation"] = round((time.monotonic() - t0) * 1e3, 1)
        if snapshots is not None:
            trial = self._phases.trial
            trial_id = trial.plan.trial_id if trial is not None else None
            control.put(ResetAdaptation(method, snapshots, self.link_address, trial_id))
        self._relay.attach(control, replies)
        with self._lock:
            self.adaptation.process = proc

    @property
    def closing(self) -> bool:
        """Whether :meth:`close` has been called (an open in progress then gives up)."""
        return self._closing.is_set()

    def _wait_ready(self, q: Any, proc: WorkerProcess, name: str) -> None:
        try:
            msg = proc.wait_for(
                q,
                READY_TIMEOUT_S,
                0.2,
                accept=lambda m: isinstance(m, Ready | WorkerError),
                cancelled=self._closing.is_set,
            )
        except NotReady as exc:
            if exc.cause == "cancelled":
                proc.end()
                raise StartFailed(
                    f"the runtime closed while the {name} process was loading"
                ) from None
            if exc.cause == "exited":
                raise StartFailed(
                    f"the {name} process exited ({exc.exitcode}) while loading"
                ) from None
            raise StartFailed(
                f"the {name} process was not ready within {READY_TIMEOUT_S:.0f} s"
            ) from None
        if isinstance(msg, WorkerError):
            raise StartFailed(msg.message)

    # --- queries ------------------------------------------------------------------------
    @property
    def phase(self) -> RuntimePhase:
        return self._phases.current(self.device.status().available)

    @property
    def estop_latched(self) -> bool:
        return self._phases.estop_latched

    @property
    def estop_flag(self) -> SharedFlag:
        """The E-STOP as the controller sees it: set the moment it is pressed (bring-up
        steps that drive a motor watch it every tick)."""
        return self._estop

    @property
    def trial_id(self) -> int | None:
        trial = self._phases.trial
        return trial.plan.trial_id if trial is not None else None

    @property
    def plan(self) -> TrialPlan | None:
        trial = self._phases.trial
        return trial.plan if trial is not None else None

    def elapsed_s(self) -> float | None:
        trial = self._phases.trial
        if trial is None or trial.started_at is None:
            return None
        return time.monotonic() - trial.started_at

    def processes(self) -> dict[str, dict[str, Any]]:
        out = {p.name: p.status() for p in (self.controller, self.adaptation)}
        canary = self._canary
        if canary is not None:
            proc = canary._proc
            out["canary"] = {
                "pid": canary.pid,
                "alive": bool(proc is not None and proc.is_alive()),
                "restarts": 0,
            }
        for entry in out.values():
            entry["scheduling"] = observed_scheduling(entry.get("pid"))
        return out

    # --- commands -----------------------------------------------------------------------
    def reserve(self) -> None:
        """Claim the exoskeleton for a trial about to start; refuses at once if not free."""
        self._phases.reserve()

    def release(self) -> None:
        """Give back a reservation that did not lead to a start."""
        self._phases.release()

    def start(
        self,
        plan: TrialPlan,
        snapshots: tuple[bytes, bytes] | None = None,
        requested_at: float | None = None,
        timeout_s: float = START_TIMEOUT_S,
    ) -> TrialStarted | TrialResult:
        """Start a reserved trial; returns once its loop has ticked (or it ended at once).

        Raises :class:`StartFailed` (with the reason) if the device or a process cannot
        start it; nothing is left running then. If the E-STOP is pressed meanwhile the
        trial never enables the motors and the returned result is ``aborted``.
        """
        entered = time.monotonic()
        requested_at = entered if requested_at is None else requested_at
        trial = _Trial(plan, requested_at, snapshots)
        self._phases.begin(trial)
        self._trial_canary = CanaryMonitor() if self._canary is not None else None
        try:
            if self._estop.is_set():
                return self._finish_without_start(trial, TrialState.ABORTED, "e-stop")
            self._check_workers()
            if self.with_adaptation and plan.spec.adapt:
                self._reset_adaptation(plan.method, snapshots, plan.trial_id)
            t_prep = time.monotonic()
            try:
                trial.connection = self.device.prepare(plan)
            except DeviceUnavailable as exc:
                raise StartFailed(str(exc)) from None
            trial.prepare_ms = round((time.monotonic() - t_prep) * 1e3, 1)
            self._stop.clear()
            self._speed.value = plan.spec.speed_mps
            try:
                self._commands.put(
                    StartTrial(self._with_connection(plan, trial), requested_at), timeout=1.0
                )
            except queue.Full:
                raise StartFailed("the controller process does not take commands") from None
            # One deadline for the whole start: the runtime never stays `starting` longer.
            deadline = entered + timeout_s
            while not trial.ended.wait(0.01):
                if trial.started_at is not None:
                    assert trial.first_tick_ms is not None
                    self._belt_changes(trial)
                    return TrialStarted(plan.trial_id, trial.first_tick_ms)
                if time.monotonic() > deadline:
                    self._stop.set()
                    raise StartFailed(
                        f"the trial did not start within {timeout_s:.0f} s "
                        f"({describe_bus(trial.connection.bus)})"
                    )
            assert trial.result is not None
            if trial.result.state is TrialState.FAULTED and trial.started_at is None:
                raise StartFailed(trial.result.fault or "the controller could not start")
            return trial.result
        except StartFailed:
            self._abandon(trial)
            raise
        except BaseException:
            self._abandon(trial)
            raise

    def _with_connection(self, plan: TrialPlan, trial: _Trial) -> TrialPlan:
        assert trial.connection is not None
        connection = trial.connection
        return replace(
            plan,
            bus=connection.bus,
            has_truth=connection.has_truth,
            keep_bus=connection.outlives_trial,
        )

    def _check_workers(self) -> None:
        if self.controller.process is None or not self.controller.process.is_alive():
            raise StartFailed("the controller process is not running")

    def _reset_adaptation(
        self, method: str, snapshots: tuple[bytes, bytes] | None, trial_id: int
    ) -> None:
        control = self._relay.control()
        if control is None:
            return
        try:
            reset = ResetAdaptation(method, snapshots, self.link_address, trial_id)
            control.put(reset, timeout=1.0)
        except queue.Full:
            raise StartFailed(
                "the adaptation process does not answer (it is replaced if it has died); "
                "try again in a few seconds"
            ) from None

    def _abandon(self, trial: _Trial) -> None:
        """A start that failed: make sure nothing runs, then back to idle."""
        self._stop.set()
        if trial.started_at is not None and not trial.ended.wait(5.0):
            log.error("controller did not end an abandoned trial")
        with contextlib.suppress(Exception):
            self.device.finish()
        self._phases.ended(trial)

    def _finish_without_start(self, trial: _Trial, state: TrialState, why: str) -> TrialResult:
        with self._end_lock:
            trial.decided = True
        result = TrialResult(
            trial.plan.trial_id,
            state,
            {"estop": True, "start": {"first_tick_ms": None}, "max_abs_torque_nm": 0.0},
            None,
            None,
            (0, 0),
            fault=why,
        )
        self._complete(trial, result)
        return result

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> TrialResult:
        """Fade torque to zero, finish the recording, snapshot; the trial's result.

        Always answers with a result: a controller that has not ended the trial within
        ``timeout_s`` is killed and the trial ends ``faulted`` (``controller_hung``)."""
        trial = self._phases.stopping()
        self._stop.set()
        if not trial.ended.wait(timeout_s):
            log.error("trial %s did not end within %.0f s of stop", trial.plan.trial_id, timeout_s)
            why = f"the controller did not end the trial within {timeout_s:.0f} s of Stop"
            proc = self.controller.process
            if proc is not None and proc.is_alive():
                self._kill_hung(proc, why)
            if not trial.ended.wait(2.0):
                self._force_end(trial, f"controller_hung: {why}")
        result = trial.result
        if result is None:  # ended by another thread a moment ago
            trial.ended.wait(1.0)
            result = trial.result or self._force_end(trial, "controller_hung: no result")
        return result

    def estop(self) -> int | None:
        """Zero torque now, latch; the trial (if any) ends ``aborted``. Never blocks."""
        self._estop.set()
        self._phases.latch_estop()
        with self._end_lock:
            trial = self._phases.trial
            if trial is None or trial.decided:
                return None  # nothing runs (or its end was recorded just before)
            trial.ending = "estop"
            return trial.plan.trial_id

    def _belt_changes(self, trial: _Trial) -> None:
        """Simulation: the ``speed`` events of ``[sim] events`` are the clinician changing
        the belt speed, and hipexo's with it, at their trial times (a timer each; a
        trial that ended meanwhile is left alone)."""
        if self.cfg.device != "sim":
            return
        for e in self.cfg.sim.trial_events():
            if e.kind != "speed":
                continue

            def change(speed: float = e.speed_mps) -> None:
                if self._phases.trial is trial and trial.ending is None:
                    with contextlib.suppress(RuntimeError_):
                        self.set_speed(speed)

            timer = threading.Timer(e.at_s, change)
            timer.daemon = True
            timer.start()

    def set_speed(self, speed_mps: float) -> int:
        """The running trial's profile scales with ``speed_mps`` from its next tick (the
        caller checked it against the clinic's limits); in simulation the patient walks at
        it too. The trial's id; :class:`NotRunning` when no trial runs."""
        trial = self._phases.trial
        if trial is None or trial.started_at is None or trial.ending is not None:
            raise NotRunning("no trial is running")
        self._speed.value = float(speed_mps)
        patient = getattr(self.device, "patient", None)
        if patient is not None:
            patient("speed", float(speed_mps))
        return trial.plan.trial_id

    def patient(self, kind: str) -> bool:
        """Simulation only: make the patient of the running trial stop, walk on or trip
        now (:meth:`controller.sim.link.SimLink.patient`); False where the device is not
        simulated or no trial runs."""
        act = getattr(self.device, "patient", None)
        trial = self._phases.trial
        if act is None or trial is None or trial.started_at is None:
            return False
        return bool(act(kind))

    def clear_estop(self) -> None:
        """Release the latch; refused while a trial is still ending."""
        self._phases.clear_estop(self._estop)

    def estop_since(self) -> float | None:
        return self._phases.estop_at

    def wait(self, timeout_s: float | None = None) -> TrialResult | None:
        """Wait for the current trial to end by itself (its duration, a fault)."""
        trial = self._phases.trial
        if trial is None:
            return self.last_result
        trial.ended.wait(timeout_s)
        return trial.result

    def with_bus(
        self, fn: Callable[[Any], T], *, subject_seed: int = 0, donning: int | None = None
    ) -> T:
        """Run a bring-up step (zeroing, the direction check) on the device's bus while no
        trial runs: the runtime is claimed for its duration, so no trial can start
        meanwhile; an E-STOP latched before refuses it."""
        from controller.hardware.bringup import open_bus

        self.reserve()
        try:
            plan = TrialPlan(
                trial_id=0,
                spec=BRING_UP_SPEC.with_source(self.cfg.heel_strikes.source),
                duration_s=60.0,
                subject_seed=subject_seed,
                donning=donning,
            )
            try:
                conn = self.device.prepare(plan)
            except DeviceUnavailable as exc:
                raise StartFailed(str(exc)) from None
            try:
                bus = open_bus(conn.bus, timeout_s=5.0)
            except Exception as exc:
                raise StartFailed(str(exc)) from None
            try:
                return fn(bus)
            finally:
                bus.shutdown()
        finally:
            with contextlib.suppress(Exception):
                self.device.finish()
            self.release()

    def snapshot(self, timeout_s: float = 5.0) -> SnapshotReply | None:
        control = self._relay.control()
        with self._lock:
            proc = self.adaptation.process
        if control is None or proc is None or not proc.is_alive():
            return None
        self._relay.forget_replies()
        try:
            control.put(SnapshotRequest("requested"), timeout=1.0)
            return self._relay.snapshot_replies.get(timeout=timeout_s)
        except (queue.Empty, queue.Full):
            log.error("the adaptation process did not answer a snapshot request")
            return None

    # --- threads ------------------------------------------------------------------------
    def _watch_controller(self) -> None:
        """Events from the controller process: started, ended, errors."""
        while not self._closing.is_set():
            msg = receive(self._events, 0.1)
            trial = self._phases.trial
            if isinstance(msg, TrialStarted):
                if trial is not None and trial.plan.trial_id == msg.trial_id:
                    trial.first_tick_ms = msg.first_tick_ms
                    self._phases.started(trial)
            elif isinstance(msg, TrialEnded):
                if trial is not None and trial.plan.trial_id == msg.trial_id:
                    self._on_trial_ended(trial, msg)
            elif isinstance(msg, WorkerError):
                log.error("%s: %s", msg.process, msg.message)
                if trial is not None and msg.trial_id == trial.plan.trial_id:
                    self._on_trial_ended(
                        trial,
                        TrialEnded(
                            msg.trial_id, {"error": msg.message}, msg.message, FaultKind.OTHER
                        ),
                    )

    def _on_trial_ended(self, trial: _Trial, msg: TrialEnded, *, died: bool = False) -> None:
        """Store how ``trial`` ended (``died``: its controller process is gone)."""
        with self._end_lock:
            if trial.finishing:
                return  # another thread is ending it already
            trial.finishing = True
        summary = msg.summary.copy()
        self._announce_ending(trial, msg, summary)
        snap = (
            self.snapshot(timeout_s=3.0) if trial.plan.spec.adapt and self.with_adaptation else None
        )
        snapshots = snap.blobs if snap is not None else (trial.latest_snapshot or trial.snapshots)
        bins = snap.bins if snap is not None else (0, 0)
        summary["device"] = self._device_report(trial, summary)
        self._judge_misses(summary)
        if died:
            summary["fault_timing"] = _fault_timing(summary["device"])
            _recover_recording(Path(trial.plan.out))
        start = summary.setdefault("start", {})
        start["first_tick_ms"] = trial.first_tick_ms
        start["device_prepare_ms"] = trial.prepare_ms
        # Decided last, under the lock E-STOP takes: an E-STOP pressed at any moment
        # before this trial's end is recorded makes it aborted.
        with self._end_lock:
            trial.decided = True
            estopped = self._estop.is_set() or trial.ending == "estop"
        state, fault = _decide(estopped, msg)
        summary["estop"] = estopped
        rec = summary.get("recording", {}).get("path")
        recording = Path(rec) if rec and Path(rec).exists() else None
        if state is TrialState.FAULTED and fault:
            self.faults.append(
                RuntimeFault(
                    FaultKind.TRIAL_FAULTED,
                    f"trial {trial.plan.trial_id}: {fault}",
                    trial.plan.trial_id,
                )
            )
        result = TrialResult(trial.plan.trial_id, state, summary, recording, snapshots, bins, fault)
        self._complete(trial, result)

    def _announce_ending(self, trial: _Trial, msg: TrialEnded, summary: TrialSummary) -> None:
        """The outcome as the controller reported it, to :attr:`on_ending` at once: the
        final snapshot (up to 3 s) and the recording's checksum come after, and a server
        killed in between (0.15-0.4 s after a Stop) lost the outcome."""
        if self.on_ending is None:
            return
        state, fault = _decide(self._estop.is_set() or trial.ending == "estop", msg)
        snapshots = trial.latest_snapshot or trial.snapshots
        early = TrialResult(
            trial.plan.trial_id, state, summary.copy(), None, snapshots, (0, 0), fault
        )
        try:
            self.on_ending(early)
        except Exception:
            log.exception("keeping trial %s's outcome early failed", trial.plan.trial_id)

    def _judge_misses(self, summary: TrialSummary) -> None:
        """The loop's missed deadlines against the canary in the same seconds: a miss at a
        tick where the canary (a bare 100 Hz loop) was on time is the loop's own."""
        loop = summary.get("loop")
        monitor, self._trial_canary = self._trial_canary, None
        if not isinstance(loop, dict) or monitor is None or self._canary is None:
            return
        for item in self._canary.take():
            monitor.add(item)
        judged = monitor.judge(loop.get("missed_deadline_s") or [])
        loop["canary"] = {**judged["canary"], "lateness_hist": monitor.lateness_ms.to_dict()}
        loop["canary"]["scheduling"] = observed_scheduling(self._canary.pid)
        loop["missed_explained"] = judged.get("missed_explained")
        loop["missed_unexplained"] = judged.get("missed_unexplained")
        loop["missed_unjudged"] = judged.get("missed_unjudged")
        loop["miss_causes"] = miss_causes(
            loop.get("missed_deadline_s") or [], loop.get("missed_cause") or [], monitor
        )

    def _device_report(self, trial: _Trial, summary: TrialSummary) -> dict[str, Any]:
        """The device's report of the trial, with its motor watchdog trips counted: as
        the simulated motors reported them, or, where a device cannot say (a real bus),
        inferred from the loop's gaps longer than the watchdog (both motors trip)."""
        report = dict(self.device.finish())
        self._poll_trips(trial, report.get("watchdog_timeouts"))
        stalls = (summary.get("loop") or {}).get("stalls") or {}
        if "watchdog_timeouts" in report:
            report["watchdog_trips"] = len(report["watchdog_timeouts"] or [])
            report["watchdog_trips_source"] = "motors"
        else:
            report["watchdog_trips"] = max(trial.watchdog_trips, 2 * stalls.get("over_watchdog", 0))
            report["watchdog_trips_source"] = "inferred from the loop's command gaps"
        return report

    def _poll_trips(self, trial: _Trial, trips: list[dict[str, Any]] | None = None) -> None:
        """New motor watchdog trips of the running trial (``trips``: all of the trial's
        so far; None: ask the device): counted, and raised in :attr:`faults` (at most
        once per :data:`TRIP_BANNER_EVERY_S`)."""
        if trips is None:
            ask = getattr(self.device, "watchdog_trips", None)
            trips = ask() if ask is not None else []
        new = (trips or [])[trial.watchdog_trips :]
        if not new:
            return
        trial.watchdog_trips += len(new)
        now = time.monotonic()
        if now - trial.trip_banner_at >= TRIP_BANNER_EVERY_S:
            trial.trip_banner_at = now
            last = new[-1]
            self.faults.append(
                RuntimeFault(
                    FaultKind.MOTOR_WATCHDOG,
                    f"motor watchdog tripped during trial {trial.plan.trial_id} "
                    f"({trial.watchdog_trips} so far; {last.get('side', 'a')} motor, "
                    f"{float(last.get('since_last_command_ms', math.nan)):.0f} ms without a "
                    "command): its torque went to zero",
                    trial.plan.trial_id,
                )
            )

    def _complete(self, trial: _Trial, result: TrialResult) -> None:
        with self._end_lock:
            if trial.result is not None:
                return  # the first end of a trial is its end
            trial.result = result
        self.last_result = result
        try:
            if self.on_ended is not None:
                self.on_ended(result)
        except Exception:
            log.exception("storing trial %s failed", result.trial_id)
        finally:
            self._phases.ended(trial)
            trial.ended.set()

    def _force_end(self, trial: _Trial, fault: str) -> TrialResult:
        """The trial's end when nothing else could end it: faulted, its recording
        recovered."""
        with self._end_lock:
            trial.finishing = trial.decided = True
            estopped = self._estop.is_set() or trial.ending == "estop"
        _recover_recording(Path(trial.plan.out))
        rec = Path(trial.plan.out)
        state = TrialState.ABORTED if estopped else TrialState.FAULTED
        result = TrialResult(
            trial.plan.trial_id,
            state,
            {"recording": {"path": str(rec)}, "estop": estopped},
            rec if rec.exists() else None,
            trial.latest_snapshot or trial.snapshots,
            (0, 0),
            "e-stop" if estopped else fault,
        )
        self._complete(trial, result)
        return trial.result or result

    def _kill_hung(self, proc: WorkerProcess, why: str) -> None:
        """A controller that does not answer: the trial it runs ends ``controller_hung``
        (decided by the supervising thread when it sees the process gone)."""
        trial = self._phases.trial
        if trial is not None and not trial.ended.is_set() and trial.hung is None:
            trial.hung = why
        self.faults.append(
            RuntimeFault(
                FaultKind.CONTROLLER_HUNG,
                f"controller_hung: {why}; killed and replaced",
                trial.plan.trial_id if trial is not None else None,
            )
        )
        log.error("controller process %s hung (%s): killing it", proc.pid, why)
        proc.end()

    def _supervise(self) -> None:
        """Process liveness: replace a dead controller or adaptation process."""
        last_snap = time.monotonic()
        while not self._closing.wait(0.05):
            ctrl = self.controller.process
            if ctrl is not None and not ctrl.is_alive() and not self._closing.is_set():
                code = ctrl.exitcode
                self.controller.restarts += 1
                trial = self._phases.trial
                hung = trial.hung if trial is not None else None
                if hung is None:  # a hung one was announced when it was killed
                    self.faults.append(
                        RuntimeFault(
                            FaultKind.CONTROLLER_EXITED,
                            f"controller process exited ({code})",
                            trial.plan.trial_id if trial is not None else None,
                        )
                    )
                if trial is not None and not trial.ended.is_set():
                    if hung is not None:
                        kind, fault = FaultKind.CONTROLLER_HUNG, f"controller_hung: {hung}; killed"
                    else:
                        kind, fault = (
                            FaultKind.CONTROLLER_EXITED,
                            f"controller process exited ({code})",
                        )
                    summary: TrialSummary = {
                        "recording": {"path": trial.plan.out},
                        "fault": fault,
                        "fault_kind": kind.value,
                    }
                    self._on_trial_ended(
                        trial, TrialEnded(trial.plan.trial_id, summary, fault, kind), died=True
                    )
                try:
                    self._start_controller()
                except Exception:
                    log.exception("could not restart the controller process")
                    time.sleep(1.0)
            ad = self.adaptation.process
            if (
                self.with_adaptation
                and ad is not None
                and not ad.is_alive()
                and not self._closing.is_set()
            ):
                self.adaptation.restarts += 1
                trial = self._phases.trial
                self.faults.append(
                    RuntimeFault(
                        FaultKind.ADAPTATION_EXITED,
                        f"adaptation process exited ({ad.exitcode})",
                        trial.plan.trial_id if trial is not None else None,
                    )
                )
                snaps = trial.latest_snapshot or trial.snapshots if trial is not None else None
                method = trial.plan.method if trial is not None else self.cfg.adaptation.method
                try:
                    self._start_adaptation(snaps, method)
                except Exception:
                    log.exception("could not restart the adaptation process")
                    time.sleep(1.0)
            trial = self._phases.trial
            if (
                trial is not None
                and trial.started_at is not None
                and trial.plan.spec.adapt
                and time.monotonic() - last_snap > SNAPSHOT_EVERY_S
            ):
                last_snap = time.monotonic()
                control = self._relay.control()
                if control is not None:
                    with contextlib.suppress(queue.Full):
                        control.put_nowait(SnapshotRequest("periodic"))

    def _heartbeat(self) -> None:
        """Is the controller answering? Its heartbeat (and, while its loop runs, its
        latest tick) against ``[control] stall_fault_s``: a silent one is killed."""
        hung_after_s = max(self.cfg.control.stall_fault_s, HUNG_AFTER_S)
        last = time.monotonic()
        judge_from = last
        n = 0
        while not self._closing.wait(SUPERVISE_PERIOD_S):
            now = time.monotonic()
            if now - last > 3 * SUPERVISE_PERIOD_S:
                # This thread was held up itself (a host stall): let the controller beat
                # again before judging it by a heartbeat it had no chance to write.
                judge_from = now + 3 * SUPERVISE_PERIOD_S
            last = now
            n += 1
            trial = self._phases.trial
            if trial is not None and n % 5 == 0 and trial.started_at is not None:
                with contextlib.suppress(Exception):
                    self._poll_trips(trial)
            with self._lock:
                info = self.controller
                proc, beat = info.process, info.beat
            if proc is None or beat is None or now < judge_from or not proc.is_alive():
                continue
            silent_s = beat.silent_s(now)
            if silent_s > SILENT_AFTER_S:
                if info.silent_since is None:
                    info.silent_since = now - silent_s
                    log.warning(
                        "the controller process (pid %s) has not answered for %.0f ms",
                        proc.pid,
                        silent_s * 1e3,
                    )
            else:
                info.silent_since = None
            if silent_s > hung_after_s:
                why = f"the controller process did not answer for {silent_s * 1e3:.0f} ms"
                self._kill_hung(proc, why)

    def _beat_controller(self) -> None:
        """Prove to the controller that its supervisor runs: ``time.monotonic()`` into
        the shared double every :data:`SUPERVISE_PERIOD_S`, on a thread that does nothing
        else (a slow query never delays a beat). A stopped or hung runtime stops beating,
        and the controller ends its trial (``[control] supervisor_timeout_s``)."""
        while True:
            self._supervisor_beat.value = time.monotonic()
            if self._closing.wait(SUPERVISE_PERIOD_S):
                return

    def _on_snapshot(self, reply: SnapshotReply) -> None:
        """The adaptation state's latest snapshot: what a restarted adaptation resumes
        from."""
        trial = self._phases.trial
        if trial is not None:
            trial.latest_snapshot = reply.blobs

    def _canary_now(self) -> tuple[CanaryProcess | None, CanaryMonitor | None]:
        return self._canary, self._trial_canary
