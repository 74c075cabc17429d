"""The 100 Hz control loop: encoders -> phase -> torque, never waiting on anything.

Each tick (absolute deadlines, ``t0 + k * period``; never sleep-for-period):

1. read both encoders and the gait events from the exoskeleton;
2. check every sample with :class:`~controller.control.safety.InputGuard`; a bad sample never
   reaches the estimator;
3. push good samples into the per-side streaming TCN and estimate the phase; when no
   fresh estimate can be made the last one is held (zero-order hold);
4. map phase to torque with the trial's task profile and pass it through
   :class:`~controller.control.safety.TorqueGuard` (limit, slew, fade, fault latch);
5. send both commands - after a gap since the last send long enough for the motors' CAN
   watchdog to have zeroed their torque (a stalled controller or host), the guards restart
   from zero and fade in; a gap over ``[control] stall_fault_s`` is the fault
   ``controller_stall``;
6. every third heel strike of a side, hand the last two cycles (with 1 s of history) to
   the adaptation process, and swap in new head weights that have arrived - only here,
   at the tick boundary.

Every queue the loop writes to is bounded and written with ``put_nowait``; a full
queue drops the item and counts it. The loop is a plain function of its inputs, so it
runs in a thread in tests and as the controller process in production.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import queue
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controller.adaptation.schedule import AdaptationSchedule
from controller.control.assist import AssistGate
from controller.control.gait_events import ContraFusion, refine_heel_strikes
from controller.control.safety import InputGuard, InputLimits, InputStatus, TorqueGuard
from controller.control.stats import LabelPhaseError, LoopStats
from controller.control.torque import TorqueProfiles
from controller.core.config import Config
from controller.core.faults import FaultKind
from controller.core.messages import (
    TELEMETRY_DTYPE,
    AdaptationJob,
    BinInfo,
    Exoskeleton,
    HeadUpdate,
    LoopHealth,
    Reading,
    TelemetryBatch,
    UpdateReport,
)
from controller.core.spec import TrialSpec
from controller.core.summary import TrialSummary
from controller.core.tables import HeelStrikeSource
from controller.estimator.frozen import FrozenTCN
from controller.estimator.runtime import StreamingEstimator
from controller.recording import topics
from controller.runtime.canary import DeadlineWaiter
from controller.runtime.workers import parent_alive

FloatArray = NDArray[np.float64]
SIDES = ("left", "right")
#: Messages taken from the adaptation queue per tick: one per side. A backlog (an
#: adaptation process continued after a stall) is spread over ticks.
UPDATES_PER_TICK = 2
#: How often (ticks) the loop asks whether a collection is due, and how much time must be
#: left before the next deadline to run one (run(): the heap is frozen, young
#: collections take well under a millisecond).
GC_EVERY_TICKS = 5
GC_SLACK_S = 0.005
#: A late tick's cause as the loop sees it (_explain_miss); the runtime names a "wake"
#: or "compute" at a moment the canary was late too "host", and a "wake" at which the
#: canary was on time "gil_wait" (another thread of the process held the interpreter:
#: the canary, a bare loop in its own process, woke on time).
MISS_CAUSES = ("gc", "wake", "bus", "handback", "compute")


class EventSource(Protocol):
    """Kinematic heel-strike detector interface (one per side)."""

    def push(self, hip_deg: float) -> bool: ...


@dataclass(frozen=True)
class LoopSpec:
    """One trial as the loop runs it: the clinician's spec, whole, and the loop's own."""

    #: The trial as asked for (its heel-strike source resolved).
    trial: TrialSpec
    duration_s: float
    task_label: str = ""
    #: Kinematic heel strikes only: the heel strike follows the detected flexion peak by
    #: this fraction of the stride (fitted on able-bodied data); None: labels are the
    #: events as they arrive (force plate, footswitch).
    #: A pair: per side (left, right), a subject's stored per-task calibration.
    label_offset_fraction: float | tuple[float, float] | None = None
    #: Kinematic labels: fuse the flexion maximum with the other hip's extension maximum
    #: (:func:`controller.control.gait_events.refine_heel_strikes`, fitted on able-bodied data
    #: beside the offset); None: the flexion maximum alone (a stored per-patient
    #: calibration fits that alone).
    label_contra_fusion: ContraFusion | None = None
    #: Encoder readings of the patient standing (deg per side), subtracted from every
    #: reading: the estimator sees hip angles referenced to neutral standing.
    zero_offsets_deg: tuple[float, float] = (0.0, 0.0)
    trial_id: int = 0

    @property
    def task(self) -> str:
        return self.trial.task.value

    @property
    def speed_mps(self) -> float:
        return self.trial.speed_mps

    @property
    def adapt(self) -> bool:
        return self.trial.adapt

    @property
    def assist(self) -> bool:
        """False: a transparent trial - estimation and adaptation run, torque stays zero."""
        return self.trial.assist

    @property
    def heel_strikes(self) -> str:
        return self.trial.source.value


class Recorder(Protocol):
    def record(
        self, topic: str, payload: dict[str, Any], log_time_ns: int | None = None
    ) -> bool: ...

    def now_ns(self) -> int: ...


class _History:
    """The last few seconds of both hips, indexed by absolute tick."""

    def __init__(self, capacity: int) -> None:
        self.buf = np.full((capacity, 2), np.nan)
        self.capacity = capacity
        self.count = 0

    def append(self, left: float, right: float) -> None:
        self.buf[self.count % self.capacity] = (left, right)
        self.count += 1

    def window(self, start: int, stop: int) -> FloatArray | None:
        """Ticks [start, stop] inclusive, or None if no longer (or not yet) held."""
        if start < max(0, self.count - self.capacity) or stop >= self.count:
            return None
        idx = np.arange(start, stop + 1) % self.capacity
        return self.buf[idx].copy()


_LIMITS = InputLimits()


def usable(value_deg: float) -> bool:
    return math.isfinite(value_deg) and _LIMITS.min_deg <= value_deg <= _LIMITS.max_deg


def fill_short_gaps(window: FloatArray, max_gap: int) -> FloatArray:
    """Linearly bridge runs of at most ``max_gap`` missing samples; longer runs stay NaN."""
    out = window.copy()
    for c in range(out.shape[1]):
        col = out[:, c]
        bad = ~np.isfinite(col)
        if not bad.any() or bad.all():
            continue
        idx = np.arange(len(col))
        edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        for start, stop in zip(
            np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True
        ):
            if stop - start <= max_gap and start > 0 and stop < len(col):
                col[start:stop] = np.interp(
                    idx[start:stop], [start - 1, stop], col[[start - 1, stop]]
                )
    return out


def _stages_ms(res: HeadUpdate, applied_s: float) -> dict[str, float]:
    """An update's stages (ms; :data:`controller.control.stats.UPDATE_STAGES`) from its
    stamps, applied at the tick that started at ``applied_s``; without the controller's
    link (a test's direct queues) its two hops are NaN and ``apply`` runs from the
    result's leaving the adaptation."""
    st = res.stages
    assert st is not None
    sent_job, got = st.job_link_s, st.result_link_s
    computed = st.features_ms + st.ranking_ms + st.solve_ms
    return {
        "trigger": st.trigger_ms,
        "to_link": (sent_job - res.t_trigger_s) * 1e3,
        "to_adaptation": (
            st.received_s - (sent_job if math.isfinite(sent_job) else res.t_trigger_s)
        )
        * 1e3,
        "features": st.features_ms,
        "ranking": st.ranking_ms,
        "solve": st.solve_ms,
        "pack": (st.sent_s - st.received_s) * 1e3 - computed,
        "hand_back": (got - st.sent_s) * 1e3,
        "apply": (applied_s - (got if math.isfinite(got) else st.sent_s)) * 1e3,
    }


def _replay_bin(b: BinInfo) -> topics.ReplayBin:
    return topics.ReplayBin(key=list(b.key), latent=list(b.latent), rmse_pct=b.rmse_pct)


class ControlLoop:
    def __init__(
        self,
        cfg: Config,
        spec: LoopSpec,
        exo: Exoskeleton,
        models: Sequence[FrozenTCN],
        profiles: TorqueProfiles,
        adapt_jobs: Any | None = None,
        adapt_results: Any | None = None,
        recorder: Recorder | None = None,
        detectors: list[EventSource] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        estop: Any | None = None,
        telemetry: Any | None = None,
        parent_pid: int | None = None,
        on_first_tick: Callable[[float], None] | None = None,
        tick_clock: Any | None = None,
        speed: Any | None = None,
    ) -> None:
        self.cfg, self.spec, self.exo = cfg, spec, exo
        self.profiles = profiles
        self.rate_hz = cfg.control.rate_hz
        self.period_s = 1.0 / self.rate_hz
        self.estimators = [StreamingEstimator(m) for m in models]
        self.rf = models[0].rf
        self.inputs = [InputGuard(InputLimits(), self.rate_hz) for _ in SIDES]
        self.torque = [TorqueGuard.from_config(cfg) for _ in SIDES]
        #: This tick's request to the guards (the profile at the estimated phase), recorded.
        self._requested = (0.0, 0.0)
        # The motor measures silence on its own clock and delivery can stretch a gap by a
        # tick, so a gap within one tick of the watchdog already restarts the command.
        self.restart_after_s = cfg.control.motor_watchdog_s - self.period_s
        self.watchdog_s = cfg.control.motor_watchdog_s
        self.stall_fault_s = cfg.control.stall_fault_s
        self._last_send_s: float | None = None
        #: The current tick's deadline and the moment it woke (where a stall was spent).
        self._deadline_s: float | None = None
        self._tick_start_s: float | None = None
        self.stalls = 0
        self.stalls_over_watchdog = 0
        self.longest_stall_s = 0.0
        self.adapt_jobs, self.adapt_results = adapt_jobs, adapt_results
        self.recorder = recorder
        self.detectors = detectors
        self.clock, self.sleep = clock, sleep
        # Sleep to just before each deadline and spin the rest (a plain sleep overshoots
        # by ~0.1-0.2 ms); only against the real clock - a test's fake clock never moves
        # while spinning.
        spin_s = cfg.control.deadline_spin_s if clock is time.monotonic else 0.0
        self.waiter = DeadlineWaiter(spin_s, clock=clock, sleep=sleep)
        self.estop, self.telemetry, self.parent_pid = estop, telemetry, parent_pid
        self.on_first_tick = on_first_tick
        #: Shared with the runtime (a ``multiprocessing`` double): the monotonic time of
        #: the latest tick while the timed loop runs, 0 outside it - the runtime's proof
        #: that the loop (not only its process) is alive.
        self.tick_clock = tick_clock
        self.telemetry_dropped = 0
        self._tele_every = max(1, round(self.rate_hz / 20))
        self._tele_buf = np.zeros(self._tele_every, dtype=TELEMETRY_DTYPE)
        self._tele_n = 0
        self._tele_updates: list[UpdateReport] = []
        self.history = _History(round(8.0 * self.rate_hz))
        # The frozen blocks' features of every tick, as the streaming estimator computed
        # them (NaN where it was not fed): sent with each adaptation job, so the
        # adaptation process does not compute them again (the streaming features equal
        # the batch ones exactly when every tick of the window was fed).
        self._features = np.full(
            (2, self.history.capacity, self.estimators[0].model.channels), np.nan, dtype=np.float32
        )
        # Which ticks fed the estimator (NaN features where it was fed but not yet full:
        # a trial's first window): a job whose every tick was fed carries its features
        # from the first whole window on (the trial's first updates too, which otherwise
        # were computed again in the adaptation process: 10-14 ms, an update a tick late).
        self._fed = np.zeros((2, self.history.capacity), dtype=bool)
        # Per side: which heel strike triggers an update, what it carries, when it leaves
        # (the offline evaluation walks the same schedule).
        self.schedule = [AdaptationSchedule.from_config(cfg.adaptation) for _ in SIDES]
        self.phase = [math.nan, math.nan]
        self.tick = 0
        # Assistance that follows the patient (controller/control/assist.py).
        gated = spec.trial.gated(cfg.assist.enabled)
        self.gate = AssistGate(
            dataclasses.replace(cfg.assist, enabled=gated),
            self.rate_hz,
            zeroed=spec.zero_offsets_deg != (0.0, 0.0),
        )
        self._walking = [False, False]
        self._scale = (1.0, 1.0)
        #: Shared with the runtime (a ``multiprocessing`` double): the belt speed the
        #: profile scales with, which a clinician may change during the trial; None:
        #: the trial's speed throughout.
        self.speed_value = speed
        self.speed_mps = spec.speed_mps
        self.assist_ticks = [0, 0]
        self.held_ticks = [0, 0]
        self.reduced_ticks = [0, 0]
        self.assist_events: list[dict[str, Any]] = []
        self.speed_changes: list[dict[str, Any]] = []
        # statistics
        # Per-tick statistics in compact float arrays: a 4 h clinic trial is 1.4 M ticks.
        # Fixed memory however long the trial (a clinic trial may run 4 h = 1.44 M ticks).
        self.stats = LoopStats(self.rate_hz)
        self.label_error = LabelPhaseError(self.rate_hz, self.history.capacity)
        self.holds = [0, 0]
        self.updates = 0
        self.rejected_updates = 0
        self.dropped_jobs = 0
        #: Updates dropped as older than ``[adaptation] max_update_age_s``.
        self.stale_updates = 0
        self.max_update_age_s = cfg.adaptation.max_update_age_s
        self.fault: str | None = None
        self.fault_kind: FaultKind | None = None
        # What a late tick spent its time on (_explain_miss): the bus exchange (read and
        # send) and the hand-back of head updates of the current tick, and the garbage
        # collections of the last moments (gc.callbacks, whichever thread ran them).
        self._bus_s = 0.0
        self._handback_s = 0.0
        self._gc_start = math.nan
        self._gc_spans: deque[tuple[float, float]] = deque(maxlen=16)
        #: Collections the loop ran itself between ticks (run(): the heap is frozen and
        #: automatic collection off), and their longest (ms).
        self.slack_collections = 0
        self.longest_slack_collection_ms = 0.0

    @property
    def strike_count(self) -> list[int]:
        """Heel strikes counted so far, per side."""
        return [sched.count for sched in self.schedule]

    @property
    def log(self) -> list[str]:
        """The loop's log lines kept so far (the first and the latest, bounded)."""
        return self.stats.log.last(len(self.stats.log))

    # --- one tick ---------------------------------------------------------------------
    def step(self, now_s: float) -> tuple[float, float]:
        self._tick_start_s = now_s
        t_read = self.clock()
        reading = self._zeroed(self.exo.read())
        t_swap = self.clock()
        self._swap_weights(now_s)
        t_swapped = self.clock()
        self._bus_s, self._handback_s = t_swap - t_read, t_swapped - t_swap
        ok = [False, False]
        for s in range(2):
            status = self.inputs[s].check(reading.hip_deg[s], reading.age_s[s])
            ok[s] = status is InputStatus.OK
            if not ok[s] and self.inputs[s].counts[status.value] == 1:
                self._log("warning", f"{SIDES[s]} encoder: {status.value}; holding, torque fades")
        # History keeps every real reading (a stale one repeats the last reply's value);
        # only values that are not angles at all are left out.
        hist = [v if usable(v) else math.nan for v in reading.hip_deg]
        self.history.append(hist[0], hist[1])
        row = self.tick % self.history.capacity
        for s in range(2):
            ipsi, contra = reading.hip_deg[s], reading.hip_deg[1 - s]
            self._features[s, row] = np.nan
            self._fed[s, row] = ok[0] and ok[1]
            if ok[0] and ok[1]:
                est = self.estimators[s]
                feats = est.push(ipsi, contra)
                if est.ready:
                    self._features[s, row] = feats
                    out = est.estimate(feats)
                    self.phase[s] = float(
                        np.mod(np.arctan2(out[1], out[0]) / (2 * np.pi), 1.0) * 100
                    )
                    continue
            self.holds[s] += 1  # zero-order hold of the last estimate
        self.label_error.push(self.tick, self.phase[0], self.phase[1])
        strikes = self._gate(hist, self._heel_strikes(reading, ok))
        for s in range(2):
            if strikes[s]:
                self._on_heel_strike(s, now_s)
        self._send_pending()
        self._follow_speed()
        wanted = self.profiles.torque_nm(self.spec.task, self.speed_mps, np.array(self.phase))
        for s in range(2):
            if self.inputs[s].faulted and not self.torque[s].faulted:
                self._set_fault(FaultKind.ENCODER, f"{SIDES[s]} encoder input bad for too long")
        if reading.faults:
            for f in reading.faults:
                self._set_fault(FaultKind.of_bus(f.split(":", 1)[0]), f)
        if not self.spec.assist:
            wanted = np.zeros(2)  # transparent: estimate and adapt, never assist
        self._requested = (float(wanted[0]), float(wanted[1]))
        self._check_gap()
        cmd = tuple(
            self.torque[s](float(wanted[s]), ok[s] and math.isfinite(self.phase[s]), self._scale[s])
            for s in range(2)
        )
        # The tick is recorded at the moment its command went out: a process stopped
        # between the send and the record would otherwise stamp an old command after
        # the gap, where the file would show a step the motor never saw.
        sent_ns = self.recorder.now_ns() if self.recorder is not None else None
        t_send = self.clock()
        self.exo.send((cmd[0], cmd[1]))
        self._bus_s += self.clock() - t_send
        self._record(reading, cmd, strikes, sent_ns)
        self.tick += 1
        return cmd[0], cmd[1]

    def _gate(self, hip: list[float], strikes: tuple[bool, bool]) -> tuple[bool, bool]:
        """The walking state and confidence of both sides: the assist scale asked of the
        torque guards, and the heel strikes that are steps (none while the hips are
        still). A side that stops walking interrupts its adaptation schedule: no update
        spans a pause."""
        scale, steps = self.gate.update(
            self.tick, (hip[0], hip[1]), (self.phase[0], self.phase[1]), strikes
        )
        self._scale = scale
        t_s = self.tick / self.rate_hz
        for s in range(2):
            g = self.gate.sides[s]
            if g.walking != self._walking[s]:
                self._walking[s] = g.walking
                if not g.walking:
                    self.schedule[s].interrupt()
                word = "walking" if g.walking else g.state.value
                self.assist_events.append({"t_s": round(t_s, 2), "side": SIDES[s], "state": word})
                if len(self.assist_events) > 200:
                    del self.assist_events[1:101]  # the first and the latest, bounded
                self._log("info", f"{SIDES[s]}: {word} at {t_s:.2f} s")
            in_force = self.torque[s].assist
            if in_force >= 0.999:
                self.assist_ticks[s] += 1
            elif in_force <= 0.001:
                self.held_ticks[s] += 1
            else:
                self.reduced_ticks[s] += 1
        return steps

    def _follow_speed(self) -> None:
        """The belt speed the profile scales with, as the clinician set it (recorded)."""
        if self.speed_value is None:
            return
        speed = float(self.speed_value.value)
        if speed == self.speed_mps or not math.isfinite(speed) or speed <= 0.0:
            return
        self.speed_mps = speed
        t_s = round(self.tick / self.rate_hz, 2)
        self.speed_changes.append({"t_s": t_s, "speed_mps": speed})
        self._emit(topics.TrialSpeed(speed, "change"))
        self._log("info", f"speed {speed:g} m/s from {t_s:.2f} s")

    def _check_gap(self) -> None:
        """Just before a send: was the last one long enough ago for the motors' watchdog
        to have cut their torque? Then the command starts from zero and fades in (the
        motor would otherwise jump from zero to the old command); too long a gap is the
        fault ``controller_stall``."""
        now = self.clock()
        last, self._last_send_s = self._last_send_s, now
        if last is None:
            return
        gap_s = now - last
        if gap_s <= self.restart_after_s:
            return
        self.stalls += 1
        self.stalls_over_watchdog += gap_s > self.watchdog_s
        self.longest_stall_s = max(self.longest_stall_s, gap_s)
        for g in self.torque:
            g.restart()
        gap_ms = gap_s * 1e3
        if gap_s > self.stall_fault_s:
            self._set_fault(
                FaultKind.CONTROLLER_STALL,
                f"controller_stall: no command for {gap_ms:.0f} ms "
                f"(more than [control] stall_fault_s = {self.stall_fault_s * 1e3:.0f} ms; "
                f"{self._where_stalled(now)})",
            )
        else:
            self._log(
                "warning",
                f"stall: no command for {gap_ms:.0f} ms (motors' watchdog "
                f"{self.watchdog_s * 1e3:.0f} ms); the torque fades in again from zero",
            )

    def _where_stalled(self, now_s: float) -> str:
        """Where a gap was spent: waking late for the tick (the host or a lock held the
        loop off its core) or inside the tick before its send (a read, a computation)."""
        start, deadline = self._tick_start_s, self._deadline_s
        if start is None or deadline is None:
            return "outside a tick"
        return (
            f"woke {max(0.0, start - deadline) * 1e3:.0f} ms after its deadline, "
            f"{(now_s - start) * 1e3:.0f} ms in the tick before its send"
        )

    def _zeroed(self, reading: Reading) -> Reading:
        z = self.spec.zero_offsets_deg
        if z == (0.0, 0.0):
            return reading
        reading.hip_deg = (reading.hip_deg[0] - z[0], reading.hip_deg[1] - z[1])
        return reading

    def _heel_strikes(self, reading: Reading, ok: list[bool]) -> tuple[bool, bool]:
        if self.spec.heel_strikes == HeelStrikeSource.KINEMATIC and self.detectors is not None:
            return (
                bool(ok[0] and self.detectors[0].push(reading.hip_deg[0])),
                bool(ok[1] and self.detectors[1].push(reading.hip_deg[1])),
            )
        return reading.heel_strikes

    def _on_heel_strike(self, side: int, now_s: float) -> None:
        schedule = self.schedule[side]
        due = schedule.heel_strike(self.tick)
        cycle = schedule.last_cycle()
        if self.spec.label_offset_fraction is None and cycle is not None:
            # The heel strikes are the labels here (refined ones are scored when sent).
            self.label_error.cycle(side, cycle[0], self.tick, self.tick)
        if not self.spec.adapt or self.adapt_jobs is None or due is None:
            return
        if self.spec.label_offset_fraction is not None:
            refined = self._refine_labels(side, list(due.detections))
            if refined is None:
                self._log("info", f"{SIDES[side]}: skipped an update (labels not refined)")
                return
            labels, ready = refined
            # Sent once its last label (and, fused, the other hip's samples it needs) has
            # passed; fused labels are computed again then, on those samples.
            schedule.hold(due, labels, ready)
            return
        self._send_job(side, list(due.labels))

    def _refine_labels(self, side: int, detections: list[int]) -> tuple[list[int], int] | None:
        """Backward labels for kinematic heel strikes, timed non-causally over the
        retrospective window (:func:`controller.control.gait_events.refine_heel_strikes`, with the
        able-bodied offset correction, fused with the other hip's extension maximum when
        ``label_contra_fusion`` is set: the one function the offline evaluation labels
        with); the trigger stays causal. Returns the label ticks and the tick from which
        all are known; called again at that tick, it gives the final labels."""
        span = round(1.8 * self.rate_hz) + 2  # 3 x the 0.6 s search window
        start = max(detections[0] - span, self.history.count - self.history.capacity)
        window = self.history.window(start, self.tick)
        if window is None or not np.all(np.isfinite(window[:, side])):
            return None
        det = np.asarray(detections, dtype=np.int64) - start
        offset = self.spec.label_offset_fraction
        per_side = offset[side] if isinstance(offset, tuple) else (offset or 0.0)
        fusion = self.spec.label_contra_fusion
        labels, ready = refine_heel_strikes(
            window[:, side],
            det,
            self.rate_hz,
            per_side,
            contra_deg=None if fusion is None else window[:, 1 - side],
            contra_offset_fraction=None if fusion is None else fusion.contra_offset_fraction,
            agree_fraction=0.0 if fusion is None else fusion.agree_fraction,
        )
        lab = [int(v) + start for v in labels]
        if any(b <= a for a, b in zip(lab, lab[1:], strict=False)):
            return None
        return lab, int(ready.max()) + start

    def _send_pending(self) -> None:
        for side in range(2):
            due = self.schedule[side].due(self.tick)
            if due is None:
                continue
            labels = list(due.labels)
            if self.spec.label_contra_fusion is not None:
                final = self._refine_labels(side, list(due.detections))
                if final is None or final[1] > self.tick:
                    self._log("info", f"{SIDES[side]}: skipped an update (labels not refined)")
                    continue
                labels = final[0]
            self._send_job(side, labels)

    def _send_job(self, side: int, bounds: list[int]) -> None:
        """The last cycles of ``side`` between heel-strike ticks ``bounds`` (with 1 s of
        history before the first) to the adaptation process, never waiting."""
        assert self.adapt_jobs is not None
        if self.spec.label_offset_fraction is not None:
            for a, b in zip(bounds, bounds[1:], strict=False):
                self.label_error.cycle(side, a, b, self.tick)
        first = bounds[0] - (self.rf - 1)
        window = self.history.window(first, bounds[-1])
        if window is not None:
            window = fill_short_gaps(window, max_gap=round(0.1 * self.rate_hz))
        if window is None or not np.all(np.isfinite(window)):
            self._log("info", f"{SIDES[side]}: skipped an update (incomplete history)")
            return
        idx = np.arange(first, bounds[-1] + 1) % self.history.capacity
        feats = self._features[side, idx]
        if self._fed[side, idx].all() and np.all(np.isfinite(feats[self.rf - 1 :])):
            feats = feats.copy()
            feats[: self.rf - 1] = np.nan  # only whole-window samples are labelled
        else:
            feats = None  # a tick was not fed: the adaptation process recomputes them
        t_trigger = self.clock()
        job = AdaptationJob(
            side=side,
            tick=self.tick,
            # The trigger is when the job leaves the loop: latency is measured from here
            # to the first tick that uses the new weights.
            t_trigger_s=t_trigger,
            trigger_ms=(t_trigger - (self._tick_start_s or t_trigger)) * 1e3,
            hip_deg=window,
            heel_strikes=tuple(b - first for b in bounds),
            task=self.spec.task_label,
            first_tick=first,
            features=feats,
            trial_id=self.spec.trial_id,
        )
        try:
            self.adapt_jobs.put_nowait(job)
        except queue.Full:
            self.dropped_jobs += 1

    def _swap_weights(self, now_s: float) -> None:
        """At most :data:`UPDATES_PER_TICK` messages from the adaptation queue per tick
        (the backlog of a stalled adaptation process is spread over ticks, never taken in
        one), each older than ``[adaptation] max_update_age_s`` dropped and counted."""
        if self.adapt_results is None:
            return
        for _ in range(UPDATES_PER_TICK):
            try:
                res = self.adapt_results.get_nowait()
            except queue.Empty:
                return
            if not isinstance(res, HeadUpdate) or res.trial_id != self.spec.trial_id:
                continue  # not an update, or an earlier trial's still in flight
            if now_s - res.t_trigger_s > self.max_update_age_s:
                self.stale_updates += 1
                if self.stale_updates == 1:
                    self._log(
                        "warning",
                        f"{SIDES[res.side]}: dropped an update older than "
                        f"{self.max_update_age_s:g} s (adaptation was behind)",
                    )
                continue
            self._apply_update(res, now_s)

    def _apply_update(self, res: HeadUpdate, now_s: float) -> None:
        side = res.side
        self.updates += 1
        if res.accepted:
            self.estimators[side].set_head(res.w, res.b)
            self.gate.head_changed(side)
        else:
            self.rejected_updates += 1
        latency = (now_s - res.t_trigger_s) * 1e3
        self.stats.latency.add(latency)
        if res.stages is not None:
            self.stats.update_stages(_stages_ms(res, now_s))
        self._tele_updates.append(
            UpdateReport(
                side=SIDES[side],
                latency_ms=latency,
                t_s=self.tick / self.rate_hz,
                bins=res.bins,
                replayed=res.replayed,
                bin_table=res.bin_table,
                key=res.key,
                current_latent=res.current_latent,
            )
        )
        self._emit(
            topics.AdaptationUpdate(
                side=SIDES[side],
                latency_ms=latency,
                bins=res.bins,
                replayed=list(res.replayed),
                compute_ms=res.compute_ms,
                accepted=res.accepted,
                loss=res.loss,
            )
        )
        self._emit(
            topics.ReplayBins(side=SIDES[side], bins=[_replay_bin(b) for b in res.bin_table])
        )

    def _emit(self, message: topics.Message, log_time_ns: int | None = None) -> None:
        """Record ``message`` on its topic (its type declares the channel's schema)."""
        if self.recorder is not None:
            self.recorder.record(message.TOPIC, message.payload(), log_time_ns)

    def fault_from_outside(
        self, why: str, kind: FaultKind = FaultKind.RUNAWAY, *, fade: bool = False
    ) -> None:
        """Another thread (the runaway guard, the supervisor's watch) ends the loop at its
        next tick with ``why`` as its fault: torque latched at zero, or (``fade``: the
        exoskeleton itself is fine) faded at the slew limit as a Stop does."""
        if not fade:
            self._set_fault(kind, why)
        elif self.fault is None:
            self.fault, self.fault_kind = why, kind
            self._log("error", f"fault: {why}; torque fades to zero")

    def _set_fault(self, kind: FaultKind, why: str) -> None:
        for g in self.torque:
            g.latch_fault()
        if self.fault is None:
            self.fault, self.fault_kind = why, kind
            self._log("error", f"fault: {why}; torque zero")

    def _log(self, level: str, message: str) -> None:
        self.stats.log.append(f"{level}: {message}")
        if self.recorder is not None:
            t_ns = self.recorder.now_ns()
            self._emit(topics.Log.entry(level, message, t_ns, name="controller"), t_ns)

    def _record(
        self,
        reading: Reading,
        cmd: tuple[float, ...],
        strikes: tuple[bool, bool],
        sent_ns: int | None = None,
    ) -> None:
        truth = reading.truth_phase_pct
        if truth is not None and self.estimators[0].ready:
            self.stats.errors.add(
                self.tick / self.rate_hz,
                abs((self.phase[0] - truth[0] + 50.0) % 100.0 - 50.0),
                abs((self.phase[1] - truth[1] + 50.0) % 100.0 - 50.0),
            )
        self._telemetry(reading, cmd)
        if self.recorder is None:
            return
        self._emit(topics.HipAngles(reading.hip_deg[0], reading.hip_deg[1]), sent_ns)
        self._emit(topics.PhaseEstimate(self.phase[0], self.phase[1]), sent_ns)
        self._emit(
            topics.TorqueCommand(
                cmd[0],
                cmd[1],
                left_applied_nm=reading.applied_torque_nm[0],
                right_applied_nm=reading.applied_torque_nm[1],
                left_requested_nm=self._requested[0],
                right_requested_nm=self._requested[1],
            ),
            sent_ns,
        )
        for s in range(2):
            if strikes[s]:
                self._emit(
                    topics.GaitEvent(SIDES[s], "heel_strike", source=self.spec.heel_strikes),
                    sent_ns,
                )
        if truth is not None:
            self._emit(topics.SimTruth(truth[0], truth[1], *self._reference(truth)), sent_ns)
        g = self.gate.sides
        self._emit(
            topics.AssistState(
                g[0].walking,
                g[1].walking,
                round(g[0].confidence, 3),
                round(g[1].confidence, 3),
                round(self.torque[0].assist, 3),
                round(self.torque[1].assist, 3),
                g[0].state.value,
                g[1].state.value,
            ),
            sent_ns,
        )

    def _reference(self, truth: tuple[float, float]) -> tuple[float, float]:
        """The profile at the true phase (simulation): what a perfect estimate would ask
        for; zero in a transparent trial, which asks for none. The reference at the
        heel-strike-labelled phase is known only once the cycle has ended, so it is not
        recorded live: the review computes it from the recorded heel strikes."""
        if not self.spec.assist:
            return 0.0, 0.0
        ref = self.profiles.torque_nm(self.spec.task, self.speed_mps, np.array(truth))
        return float(ref[0]), float(ref[1])

    def _telemetry(self, reading: Reading, cmd: tuple[float, ...]) -> None:
        """Batch samples and offer them to the dashboard at 20 Hz, never waiting."""
        if self.telemetry is None:
            return
        truth = reading.truth_phase_pct or (math.nan, math.nan)
        self._tele_buf[self._tele_n] = (
            self.tick / self.rate_hz,
            reading.hip_deg[0],
            reading.hip_deg[1],
            self.phase[0],
            self.phase[1],
            truth[0],
            truth[1],
            cmd[0],
            cmd[1],
            reading.applied_torque_nm[0],
            reading.applied_torque_nm[1],
        )
        self._tele_n += 1
        if self._tele_n < self._tele_every:
            return
        batch = TelemetryBatch(
            trial_id=self.spec.trial_id,
            samples=self._tele_buf.copy(),
            loop=self._health(),
            updates=tuple(self._tele_updates),
            faults=(self.fault,) if self.fault else (),
            assist=self.gate.states(),
            speed_mps=self.speed_mps,
        )
        self._tele_n = 0
        self._tele_updates = []
        try:
            self.telemetry.put_nowait(batch)
        except queue.Full:
            self.telemetry_dropped += 1

    def _health(self) -> LoopHealth:
        stats = self._loop_stats()
        return LoopHealth(
            ticks=stats["ticks"],
            missed_deadlines=stats["missed_deadlines"],
            period_ms=stats["period_ms"],
            compute_ms=stats["compute_ms"],
            jitter_p99_ms=stats["jitter_p99_ms"],
            updates=stats["updates"],
            stalls=self.stalls,
            longest_stall_ms=round(self.longest_stall_s * 1e3, 1),
        )

    # --- the timed loop -----------------------------------------------------------------
    def run(self, shutdown: Any, after_stop: Callable[[], None] | None = None) -> TrialSummary:
        """Run for the trial's duration (or until ``shutdown`` is set); return the summary.

        ``after_stop`` runs as soon as the torque is at zero (e.g. taking the motors out of
        motor mode), before the summary is computed: the motors' watchdog never waits on
        the summary."""
        n_ticks = round(self.spec.duration_s * self.rate_hz)
        # Nothing may be imported while the loop ticks: a first import (scipy.signal once
        # took 1.2 s at a trial's first kinematic update) stalls the loop past the motors'
        # watchdog. The summary names any module that was.
        modules_before = frozenset(sys.modules)
        # Collections out of the ticks: where automatic collection is off (the controller
        # process freezes the heap and disables it for the trial) the loop collects
        # between ticks with slack; every collection's span is noted for _explain_miss.
        collect_at_slack = not gc.isenabled()
        gc.callbacks.append(self._on_gc)
        # A zero command one period before the first tick: the first reading is then a
        # fresh reply, not the enable's last one (older than the input guard's stale limit
        # by the time the first tick reads it: one "encoder: stale" per side at every
        # start on the sim and CAN paths).
        self.exo.send((0.0, 0.0))
        self._emit(topics.TrialSpeed(self.speed_mps, "start"))
        t0 = self.clock() + self.period_s
        k = 0
        interrupted = False
        try:
            while k < n_ticks and not shutdown.is_set() and self.fault is None:
                deadline = t0 + k * self.period_s
                start = self.waiter.wait_until(deadline)
                if self._estopped():
                    break
                if (
                    self.parent_pid is not None
                    and k % 50 == 0
                    and not parent_alive(self.parent_pid)
                ):
                    self._log("error", "supervisor gone: stopping safely")
                    break
                if self.tick_clock is not None:
                    self.tick_clock.value = start
                self._deadline_s = deadline
                self.step(start)
                self._check_storage()
                if k == 0 and self.on_first_tick is not None:
                    self.on_first_tick(start)
                end = self.clock()
                if self.stats.tick(start, end, deadline):
                    self._explain_miss(start, end, deadline)
                    # Re-anchor rather than firing a burst of catch-up ticks.
                    k = max(k + 1, math.ceil((end - t0) / self.period_s))
                else:
                    k += 1
                if collect_at_slack and k % GC_EVERY_TICKS == 0:
                    self._collect_at_slack(t0 + k * self.period_s)
                if self.recorder is not None and self.tick % round(self.rate_hz) == 0:
                    self._emit(topics.LoopStats.of(self._loop_stats()))
        except KeyboardInterrupt:
            interrupted = True
            self._log("info", "interrupted: fading torque to zero")
        finally:
            # The loop's ticks are watched only while it ticks: the stop's fade and the
            # motors' hand-back take longer than a stall, and the process heartbeat still
            # covers a controller that hangs in them (SIGSTOP stops every thread).
            if self.tick_clock is not None:
                self.tick_clock.value = 0.0
            gc.callbacks.remove(self._on_gc)
            self._stop_safely()
            if after_stop is not None:
                after_stop()
        summary = self.summary()
        summary["interrupted"] = interrupted
        imported = sorted(set(sys.modules) - modules_before)
        summary["loop"]["imported_during_trial"] = imported[:20]
        if imported:
            summary["log"].append(
                f"warning: {len(imported)} module(s) imported while the loop ticked: "
                + ", ".join(imported[:5])
            )
        summary["loop"]["spin_share"] = round(
            self.waiter.spin_share(max(self.clock() - t0, 1e-9)), 4
        )
        return summary

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        """gc.callbacks: the span of every collection while the loop runs."""
        now = self.clock()
        if phase == "start":
            self._gc_start = now
        elif math.isfinite(self._gc_start):
            self._gc_spans.append((self._gc_start, now))
            self._gc_start = math.nan

    def _collect_at_slack(self, next_deadline_s: float) -> None:
        """Collect between ticks, when one is due (the counts past the thresholds, as
        the automatic collector decides) and the next deadline is far enough
        (:data:`GC_SLACK_S`): young generations are cheap once the heap is frozen."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = gc.get_threshold()
        if c0 < t0 or next_deadline_s - self.clock() < GC_SLACK_S:
            return
        gen = 2 if (c1 >= t1 and c2 >= t2) else 1 if c1 >= t1 else 0
        t = time.perf_counter()
        gc.collect(gen)
        ms = (time.perf_counter() - t) * 1e3
        self.slack_collections += 1
        self.longest_slack_collection_ms = max(self.longest_slack_collection_ms, ms)

    def _explain_miss(self, start_s: float, end_s: float, deadline_s: float) -> None:
        """The loop's own account of a late tick (see :data:`MISS_CAUSES`): the largest
        of the time it woke late, a collection overlapping it, the bus exchange, the
        hand-back of updates and the rest of the tick (compute, recording)."""
        gc_s = 0.0
        for a, b in self._gc_spans:
            gc_s += max(0.0, min(b, end_s) - max(a, deadline_s))
        wake_s = max(0.0, start_s - deadline_s)
        tick_s = end_s - start_s
        parts = {
            "gc": gc_s,
            "wake": max(0.0, wake_s - gc_s),
            "bus": self._bus_s,
            "handback": self._handback_s,
            "compute": max(0.0, tick_s - self._bus_s - self._handback_s - gc_s),
        }
        cause = max(parts, key=lambda k: parts[k])
        self.stats.explain_miss(cause, {k: round(v * 1e3, 3) for k, v in parts.items()})

    def _check_storage(self) -> None:
        """A recording that cannot be written (disk full, I/O error, read-only) ends the
        trial: the fault ``storage`` stops the loop, and the stop fades the torque at the
        slew limit as a clinician's Stop does (the guards are not latched at zero: the
        exoskeleton itself is fine)."""
        failure = getattr(self.recorder, "failure", None)
        if failure and self.fault is None:
            self.fault = f"storage: the recording could not be written ({failure})"
            self.fault_kind = FaultKind.STORAGE
            self.stats.log.append(f"error: fault: {self.fault}; torque fades to zero")

    def _estopped(self) -> bool:
        """E-STOP: latch zero torque and send it now."""
        if self.estop is None or not self.estop.is_set():
            return False
        self._set_fault(FaultKind.ESTOP, "e-stop")
        self._send_recorded((0.0, 0.0))
        return True

    def _stop_safely(self) -> None:
        """Fade both torques to zero at the slew limit, then send zero; an E-STOP
        during the fade zeroes at once."""
        for _ in range(round(0.3 * self.rate_hz)):
            if self._estopped():
                break
            if self.tick_clock is not None:
                self.tick_clock.value = self.clock()
            self._check_gap()  # a stop right after a stall fades from zero, not the old command
            cmd = (self.torque[0].fade_out(), self.torque[1].fade_out())
            self._send_recorded(cmd)
            if cmd == (0.0, 0.0):
                break
            self.sleep(self.period_s)
        self._send_recorded((0.0, 0.0))

    def _send_recorded(self, cmd: tuple[float, float]) -> None:
        """Send outside a tick (fade, E-STOP) and record it: the file shows the stop."""
        self._check_gap()
        self.exo.send(cmd)
        # A stop asks for zero: what it sends is the guards' fade towards it.
        self._emit(topics.TorqueCommand(cmd[0], cmd[1], math.nan, math.nan, 0.0, 0.0))

    def _assist_summary(self) -> dict[str, Any]:
        """Time assisted, held and reduced per side, the walking-state changes with their
        times, and the speed changes."""
        dt = 1.0 / self.rate_hz
        return {
            "gated": self.gate.cfg.enabled,
            "assisted_s": {SIDES[s]: round(self.assist_ticks[s] * dt, 2) for s in range(2)},
            "held_s": {SIDES[s]: round(self.held_ticks[s] * dt, 2) for s in range(2)},
            "reduced_s": {SIDES[s]: round(self.reduced_ticks[s] * dt, 2) for s in range(2)},
            "events": list(self.assist_events),
            "speed_changes": list(self.speed_changes),
            "speed_mps": self.speed_mps,
        }

    def _loop_stats(self) -> dict[str, Any]:
        return {
            "ticks": self.tick,
            "missed_deadlines": self.stats.missed,
            **self.stats.recent(),
            "updates": self.updates,
            "stale_updates": self.stale_updates,
        }

    def summary(self) -> TrialSummary:
        st = self.stats.summary()
        label = self.label_error.summary()
        return {
            "loop": {
                "ticks": self.tick,
                "missed_deadlines": st["missed_deadlines"],
                "missed_deadline_s": st["missed_deadline_s"],
                "missed_cause": st["missed_cause"],
                "miss_causes": st["miss_causes"],
                "miss_detail": st["miss_detail"],
                "slack_collections": {
                    "count": self.slack_collections,
                    "longest_ms": round(self.longest_slack_collection_ms, 3),
                },
                "period_jitter_p99_ms": st["period_jitter_p99_ms"],
                "period_jitter_max_ms": st["period_jitter_max_ms"],
                "compute_ms": st["compute_ms"],
                "period_hist": st["period_hist"],
                "jitter_hist": st["jitter_hist"],
                "estimate_holds": {SIDES[s]: self.holds[s] for s in range(2)},
                "stalls": {
                    "count": self.stalls,
                    "longest_ms": round(self.longest_stall_s * 1e3, 1),
                    "over_watchdog": self.stalls_over_watchdog,
                    "restart_after_ms": round(self.restart_after_s * 1e3, 1),
                    "fault_after_ms": round(self.stall_fault_s * 1e3, 1),
                },
            },
            "adaptation": {
                "updates": self.updates,
                "rejected": self.rejected_updates,
                "dropped_jobs": self.dropped_jobs,
                "stale_dropped": self.stale_updates,
                "max_update_age_s": self.max_update_age_s,
                "latency_ms": st["latency_ms"],
                "stages_ms": self.stats.stages_summary(),
            },
            "heel_strikes": {SIDES[s]: self.strike_count[s] for s in range(2)},
            "assist": self._assist_summary(),
            "phase_vs_truth": st["phase_vs_truth"],
            "phase_vs_labels": label,
            "label_phase_rmse_pct": label["late_rmse_pct"],
            "inputs": {
                SIDES[s]: {k: v for k, v in self.inputs[s].counts.items() if v} for s in range(2)
            },
            "max_abs_torque_nm": round(max(g.max_abs_sent_nm for g in self.torque), 4),
            "torque_limit_nm": self.torque[0].limit_nm,
            "fault": self.fault,
            "fault_kind": self.fault_kind.value if self.fault_kind is not None else None,
            "log": st["log"],
            "log_dropped": st["log_dropped"],
        }
