"""The server's side of the runtime: one warm :class:`~controller.runtime.runtime.Runtime`.

What is the server's and lives here: the runtime is opened when the server starts (its
processes load the models once, in the background, so the server answers at once and
keeps records and exports usable even without a device); trials get their recording
path in the data directory, their length from ``[clinic] max_trial_s`` (the loop fades
and completes a trial that reaches it) and their simulated patient from the subject code;
finished trials are handed to ``on_finished`` (the clinic stores them); faults are kept
until a clinician acknowledges them; the status that ``GET /api/status`` and the page show.
Everything about processes, E-STOP and start/stop is the runtime's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.adaptation.adapter import SideAdapter
from controller.core.config import Config
from controller.core.faults import RuntimeFault
from controller.core.messages import TelemetryBatch, TrialPlan, TrialStarted
from controller.core.spec import TrialSpec
from controller.runtime.devices import DeviceLink
from controller.runtime.runtime import (
    EStopLatched,
    NotRunning,
    Runtime,
    RuntimeBusy,
    StartFailed,
    TrialResult,
)

log = logging.getLogger(__name__)
#: How long a server's shutdown waits for the runtime to finish loading or closing.
SHUTDOWN_WAIT_S = 10.0

__all__ = [
    "EStopLatched",
    "NotRunning",
    "RuntimeBusy",
    "StartFailed",
    "Supervisor",
    "TrialResult",
    "subject_seed",
]


class CountingDeque(deque[RuntimeFault]):
    """A bounded deque that counts every append: entries are numbered by sequence."""

    def __init__(self, items: Any = (), maxlen: int | None = None) -> None:
        super().__init__(items, maxlen=maxlen)
        self.appended = len(self)
        self._count_lock = threading.Lock()

    def append(self, item: RuntimeFault) -> None:
        with self._count_lock:
            super().append(item)
            self.appended += 1

    def snapshot(self) -> tuple[list[RuntimeFault], int]:
        """The entries and the number appended so far, taken together."""
        with self._count_lock:
            return list(self), self.appended


def subject_seed(code: str) -> int:
    """A simulated subject's seed from its code: the same code walks the same way."""
    return int(hashlib.sha256(code.encode()).hexdigest()[:8], 16) % 1_000_000


@dataclass(frozen=True)
class Fault:
    id: int
    message: str
    at_s: float


class Supervisor:
    def __init__(
        self,
        cfg: Config,
        recordings_dir: Path,
        on_finished: Callable[[TrialResult], None],
        *,
        device: DeviceLink | None = None,
        on_ending: Callable[[TrialResult], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.recordings_dir = recordings_dir
        self.on_finished = on_finished
        #: A clinic trial runs until stopped, at most this long (then it fades, completes).
        self.max_trial_s = cfg.clinic.max_trial_s
        self.latest: dict[str, Any] = {}
        self.latest_update: dict[str, Any] | None = None
        self._faults: deque[Fault] = deque(maxlen=50)
        self._fault_ids = itertools.count(1)
        self.runtime = Runtime(
            cfg,
            device=device,
            on_ended=self._ended,
            on_telemetry=self._on_telemetry,
            on_ending=on_ending,
        )
        # The runtime's faults are a bounded ring of typed faults: counted as they are
        # appended, so new ones are told by sequence, never by a clock that can step back.
        self.runtime.faults = CountingDeque(self.runtime.faults, maxlen=self.runtime.faults.maxlen)
        self._seen_runtime_faults = 0
        self._opened = threading.Event()
        self._open_error: str | None = None
        self._opener = threading.Thread(target=self._open, name="supervisor-open", daemon=True)
        self._opener.start()

    def _open(self) -> None:
        try:
            self.runtime.open()
        except Exception as exc:
            if self.runtime.closing:  # a stop while loading is no fault: say so, plainly
                self._open_error = f"the runtime was closed before it opened: {exc}"
                log.info("%s", self._open_error)
                return
            self._open_error = f"the runtime could not start: {exc}"
            log.exception("runtime did not open")
            self._add_fault(self._open_error)
        finally:
            self._opened.set()

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        return self._opened.wait(timeout_s) and self._open_error is None

    # --- queries ------------------------------------------------------------------------
    @property
    def telemetry(self) -> deque[TelemetryBatch]:
        return self.runtime.telemetry

    @property
    def running_trial(self) -> int | None:
        return self.runtime.trial_id

    @property
    def estop_latched(self) -> bool:
        return self.runtime.estop_latched

    def status(self) -> dict[str, Any]:
        rt = self.runtime
        self._collect_runtime_faults()
        plan = rt.plan
        trial = None
        if plan is not None:
            elapsed = rt.elapsed_s()
            trial = {
                "id": plan.trial_id,
                "elapsed_s": round(elapsed, 1) if elapsed is not None else 0.0,
                **plan.spec.record(),
            }
        device = rt.device.status().as_dict()
        if not self._opened.is_set():
            device = {**device, "available": False, "reason": "the runtime is starting"}
        elif self._open_error:
            device = {**device, "available": False, "reason": self._open_error}
        return {
            "phase": rt.phase.value if self._opened.is_set() else "starting",
            "estop": {"latched": rt.estop_latched, "since": rt.estop_since()},
            "device": device,
            "processes": rt.processes(),
            "load_ms": dict(rt.load_ms),
            "trial": trial,
            "latest": self.latest,
            "latest_update": self.latest_update if plan is not None else None,
            "faults": [vars(f) for f in self._faults],
        }

    def acknowledge_fault(self, fault_id: int) -> bool:
        for f in list(self._faults):
            if f.id == fault_id:
                self._faults.remove(f)
                return True
        return False

    # --- commands -----------------------------------------------------------------------
    def reserve(self) -> None:
        """Claim the runtime for a trial (raises RuntimeBusy / EStopLatched / StartFailed)."""
        if not self._opened.wait(0.0):
            if self.runtime.estop_latched:
                raise EStopLatched("the E-STOP is latched; clear it before starting a trial")
            if not self._opened.wait(60.0):
                raise StartFailed("the runtime is still loading its models; try again shortly")
        if self._open_error:
            raise StartFailed(self._open_error)
        self.runtime.reserve()

    def release(self) -> None:
        self.runtime.release()

    def start_trial(
        self,
        trial_id: int,
        subject_code: str,
        session_id: int,
        spec: TrialSpec,
        snapshots: list[bytes] | tuple[bytes, ...] | None,
        *,
        zero_offsets_deg: tuple[float, float] = (0.0, 0.0),
        requested_at: float | None = None,
        donning: int | None = None,
        heel_strike_calibration: tuple[float, float] | None = None,
    ) -> TrialStarted | TrialResult:
        """Start a reserved trial (see :meth:`reserve`); ``spec`` as the clinic validated it
        (a spec without a heel-strike source gets the configured one)."""
        seed = subject_seed(subject_code)
        snaps = (snapshots[0], snapshots[1]) if snapshots and len(snapshots) == 2 else None
        heads = None
        if snaps is not None:
            restored = [SideAdapter.restore(self.cfg.adaptation, blob) for blob in snaps]
            heads = ((restored[0].w, restored[0].b), (restored[1].w, restored[1].b))
        plan = TrialPlan(
            trial_id=trial_id,
            spec=spec.with_source(self.cfg.heel_strikes.source),
            duration_s=self.max_trial_s,
            out=str(self.recordings_dir / f"trial-{trial_id:06d}.mcap"),
            subject_code=subject_code,
            session_id=str(session_id),
            zero_offsets_deg=zero_offsets_deg,
            initial_heads=heads,
            population="hemiplegic",
            subject_seed=seed,
            seed=seed + trial_id,
            donning=donning,
            heel_strike_calibration=heel_strike_calibration,
            replay_method=self.cfg.adaptation.method,
        )
        self.latest, self.latest_update = {}, None
        return self.runtime.start(plan, snaps, requested_at=requested_at)

    def stop_trial(self) -> TrialResult:
        return self.runtime.stop()

    def estop(self) -> int | None:
        return self.runtime.estop()

    def set_speed(self, speed_mps: float) -> int:
        return self.runtime.set_speed(speed_mps)

    def patient(self, kind: str) -> bool:
        return self.runtime.patient(kind)

    def clear_estop(self) -> None:
        self.runtime.clear_estop()

    def read_standing(self, subject_code: str, donning: int | None = None) -> tuple[float, float]:
        """Both hips' encoder readings with the patient standing (zeroing at donning)."""
        from controller.hardware.bringup import read_standing

        return self.runtime.with_bus(
            lambda bus: read_standing(bus, self.cfg),
            subject_seed=subject_seed(subject_code),
            donning=donning,
        )

    def direction_check(
        self, subject_code: str, side: str, torque_nm: float, duration_s: float
    ) -> dict[str, Any]:
        """A small torque pulse on one hip; its measured motion against the configuration."""
        from controller.hardware.bringup import BringUpError, StoppedByEStop, direction_check
        from controller.hardware.bus_faults import BusFaultError

        estop = self.runtime.estop_flag
        try:
            result = self.runtime.with_bus(
                lambda bus: direction_check(
                    bus, self.cfg, side, torque_nm, duration_s, estop=estop
                ),
                subject_seed=subject_seed(subject_code),
            )
        except StoppedByEStop as exc:
            raise EStopLatched(str(exc)) from None
        except (BringUpError, BusFaultError) as exc:
            raise StartFailed(f"the direction check could not run: {exc}") from None
        return dataclasses.asdict(result)

    # --- callbacks from the runtime -----------------------------------------------------
    def _ended(self, result: TrialResult) -> None:
        if result.fault and result.state.value == "faulted":
            self._add_fault(f"trial {result.trial_id} faulted: {result.fault}")
        self.on_finished(result)

    def _on_telemetry(self, batch: TelemetryBatch) -> None:
        h = batch.loop
        self.latest = {
            "loop": {
                "ticks": h.ticks,
                "missed_deadlines": h.missed_deadlines,
                "period_ms": h.period_ms,
                "compute_ms": h.compute_ms,
                "jitter_p99_ms": h.jitter_p99_ms,
                "updates": h.updates,
                "stalls": h.stalls,
                "longest_stall_ms": h.longest_stall_ms,
            },
            "t_s": float(batch.samples["t_s"][-1]) if len(batch.samples) else None,
            "torque_nm": (
                [
                    float(batch.samples["torque_left_nm"][-1]),
                    float(batch.samples["torque_right_nm"][-1]),
                ]
                if len(batch.samples)
                else None
            ),
        }
        if batch.updates:
            u = batch.updates[-1]
            self.latest_update = {
                "side": u.side,
                "latency_ms": u.latency_ms,
                "t_s": u.t_s,
                "bins": u.bins,
                "replayed": list(u.replayed),
                "key": list(u.key) if u.key else None,
            }

    def _add_fault(self, message: str) -> None:
        self._faults.append(Fault(next(self._fault_ids), message, time.time()))

    def _collect_runtime_faults(self) -> None:
        """The runtime's process faults not shown yet: those appended since the last look,
        by the ring's append count (a sequence), not by their wall-clock time."""
        ring = self.runtime.faults
        if not isinstance(ring, CountingDeque):
            return
        entries, total = ring.snapshot()
        new = min(total - self._seen_runtime_faults, len(entries))
        self._seen_runtime_faults = total
        for fault in entries[len(entries) - new :] if new > 0 else []:
            if not fault.with_its_trial:  # a trial's own fault comes through _ended
                self._add_fault(fault.message)

    def shutdown(self) -> None:
        """End any running trial safely (server shutdown); within seconds in every phase,
        also while the runtime is still loading (the loading gives up)."""
        with contextlib.suppress(Exception):
            self.runtime.close()
        self._opener.join(SHUTDOWN_WAIT_S)
