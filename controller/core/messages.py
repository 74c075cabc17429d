"""Typed messages between the runtime's processes, imported by both ends of every queue.

Data flow (see docs/architecture.md)::

    runtime (supervisor side)            controller process            adaptation process
      StartTrial / StopTrial ──────────►  100 Hz loop
                                           AdaptationJob ─────────────► SideAdapter.update
                                           ◄──────────────────────────── HeadUpdate
      ◄──── TelemetryBatch (20 Hz) ─────
      ◄──── TrialEnded ──────────────────
      SnapshotRequest ─────────────────────────────────────────────────►
      ◄──────────────────────────────────────────────────────────────── SnapshotReply

Every message is a frozen dataclass (or, for per-tick data, rows of the numpy structured
dtype :data:`TELEMETRY_DTYPE`), so a renamed field fails in mypy, not in a clinic.
Everything here is picklable (``multiprocessing`` queues) and free of torch and of the
simulator. The trial's state machine is :class:`TrialState`, used by the database, the
API, the runtime and the page alike.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Protocol, TypeAlias

import numpy as np
from numpy.typing import NDArray

from controller.core.tables import HeelStrikeSource

if TYPE_CHECKING:
    from controller.core.config import CanConfig
    from controller.core.faults import FaultKind
    from controller.core.spec import TrialSpec
    from controller.core.summary import TrialSummary

FloatArray = NDArray[np.float64]
SIDES: Final = ("left", "right")

#: One bin of the gait manifold: floor(latent / grid interval) on (PC1, PC2, duration).
BinKey: TypeAlias = tuple[int, int, int]


def parse_bin_key(text: str | None) -> BinKey | None:
    """A bin key as the adapter writes it (``"3,-1,11"``) as a typed triple."""
    if not text:
        return None
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"a bin key has three integers separated by commas, got {text!r}")
    a, b, c = (int(p) for p in parts)
    return (a, b, c)


class TrialState(enum.StrEnum):
    """A trial's state, one enum for database, API, runtime and dashboard.

    ``running`` covers the whole time the runtime owns the trial (starting, walking,
    stopping); the three others are final.
    """

    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"
    FAULTED = "faulted"

    @property
    def final(self) -> bool:
        return self is not TrialState.RUNNING


class RuntimePhase(enum.StrEnum):
    """Where the runtime is between trials: what ``/api/status`` reports as ``phase``."""

    UNAVAILABLE = "unavailable"  # the device cannot be reached; records stay usable
    IDLE = "idle"  # warm, no trial
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"


# --- adaptation -------------------------------------------------------------------------
@dataclass(frozen=True)
class AdaptationJob:
    """The last two cycles of one side, with 1 s of history before the first heel strike."""

    side: int
    tick: int
    t_trigger_s: float
    #: (n, 2) hip angles, left and right, degrees.
    hip_deg: FloatArray
    #: Heel-strike sample indices into ``hip_deg`` (cycles_per_update + 1 of them).
    heel_strikes: tuple[int, ...]
    task: str = ""
    #: The loop's tick of ``hip_deg[0]`` (labels in loop ticks: first_tick + heel_strikes).
    first_tick: int = 0
    #: (n, C) float32 frozen-block features of ``hip_deg``'s samples as the loop's
    #: streaming estimator computed them (NaN before the window fills); None: recompute.
    features: NDArray[np.float32] | None = None
    #: When the controller's link thread sent the job (monotonic s; NaN: not linked).
    t_link_s: float = math.nan
    #: The trial the job is of (an earlier trial's job still in flight is skipped).
    trial_id: int = 0
    #: The loop's time building the job before ``t_trigger_s`` (ms).
    trigger_ms: float = 0.0


@dataclass(frozen=True)
class BinInfo:
    key: BinKey
    latent: tuple[float, float, float]
    rmse_pct: float


@dataclass(frozen=True)
class HeadUpdate:
    """New head weights for one side, and what the update did."""

    side: int
    w: FloatArray
    b: FloatArray
    tick: int
    t_trigger_s: float
    accepted: bool
    compute_ms: float
    bins: int
    key: BinKey | None
    current_latent: tuple[float, float, float]
    replayed: tuple[str, ...]
    loss: float
    bin_table: tuple[BinInfo, ...] = ()
    #: The update's way, for its stages (``UpdateStages``; monotonic s or ms).
    stages: UpdateStages | None = None
    #: The job's trial (the loop applies only its own trial's updates).
    trial_id: int = 0


@dataclass(frozen=True)
class UpdateStages:
    """Where an update's time went, stamped on its way (every clock is
    ``time.monotonic``, one clock for every process on Linux)."""

    #: The loop's time building the job (ms).
    trigger_ms: float
    #: The job handed to the controller's link thread (NaN: no link) and into adaptation (s).
    job_link_s: float
    received_s: float
    #: Computing: the features and labels, the replay ranking, the solve or Adam (ms).
    features_ms: float
    ranking_ms: float
    solve_ms: float
    #: The result leaving the adaptation process, and reaching the controller's link (s).
    sent_s: float
    result_link_s: float = math.nan


@dataclass(frozen=True)
class SnapshotRequest:
    """Ask the adaptation process for its replay buffers and heads."""

    reason: str = "periodic"


@dataclass(frozen=True)
class SnapshotReply:
    blobs: tuple[bytes, bytes]
    bins: tuple[int, int]


@dataclass(frozen=True)
class Ready:
    """A worker process has loaded its models and is waiting for work."""

    process: str
    pid: int
    load_ms: float


@dataclass(frozen=True)
class ResetAdaptation:
    """Start a new trial's adaptation: from these snapshots, or from the baseline (None)."""

    method: str
    snapshots: tuple[bytes, bytes] | None = None
    #: The controller process's adaptation link (controller.runtime.adaptation_link) to
    #: take jobs from (None: the one it has); the trial whose jobs it takes (None: any).
    link: str | None = None
    trial_id: int | None = None


# --- telemetry --------------------------------------------------------------------------
#: One row per 100 Hz tick. NaN where unknown (no truth on a real device; no estimate yet).
TELEMETRY_DTYPE: Final = np.dtype(
    [
        ("t_s", np.float64),
        ("hip_left_deg", np.float64),
        ("hip_right_deg", np.float64),
        ("phase_left_pct", np.float64),
        ("phase_right_pct", np.float64),
        ("truth_left_pct", np.float64),
        ("truth_right_pct", np.float64),
        ("torque_left_nm", np.float64),
        ("torque_right_nm", np.float64),
        ("applied_left_nm", np.float64),
        ("applied_right_nm", np.float64),
    ]
)


@dataclass(frozen=True)
class LoopHealth:
    ticks: int
    missed_deadlines: int
    period_ms: float | None
    compute_ms: float | None
    jitter_p99_ms: float | None
    updates: int
    #: Gaps in commands long enough for the motors' watchdog (the command faded in again).
    stalls: int = 0
    longest_stall_ms: float = 0.0


@dataclass(frozen=True)
class UpdateReport:
    """An update as the page shows it (the loop adds when it took effect)."""

    side: str
    latency_ms: float
    t_s: float
    bins: int
    replayed: tuple[str, ...]
    bin_table: tuple[BinInfo, ...]
    key: BinKey | None
    current_latent: tuple[float, float, float]


@dataclass(frozen=True)
class TelemetryBatch:
    trial_id: int
    #: Rows of :data:`TELEMETRY_DTYPE`, oldest first.
    samples: NDArray[Any]
    loop: LoopHealth
    updates: tuple[UpdateReport, ...] = ()
    faults: tuple[str, ...] = ()
    #: What the assist gate does per side, in words (controller/control/assist.py).
    assist: tuple[str, str] | None = None
    #: The speed the profile scales with now (the clinician may change it mid-trial).
    speed_mps: float | None = None


# --- controller commands ----------------------------------------------------------------
@dataclass(frozen=True)
class TrialPlan:
    """What one trial is: the clinician's :class:`~controller.core.spec.TrialSpec`, whole, and
    what the runtime adds to run it on the warm controller."""

    trial_id: int
    #: The trial as asked for, its heel-strike source resolved (never None here).
    spec: TrialSpec
    duration_s: float
    out: str = ""
    subject_code: str = "SIM"
    session_id: str = "0"
    #: Encoder offsets (deg, per side) measured at donning, added to raw positions.
    zero_offsets_deg: tuple[float, float] = (0.0, 0.0)
    #: Head weights to start from, per side (resumed visits); None = baseline.
    initial_heads: tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]] | None = None
    #: Simulated patient only (device = "sim"): who walks, and the trial's random seed.
    population: str = "hemiplegic"
    subject_seed: int = 0
    seed: int = 0
    #: Simulated patient only: which donning of the cuffs (the clinic counts one per
    #: visit and one per "cuff re-donned"); the simulated device's cuff offset and
    #: standing posture follow it, so zeroing and the trials after it share them.
    donning: int | None = None
    #: Kinematic heel strikes: the subject's stored per-task calibration (interval from
    #: the flexion maximum to heel contact, fraction of the stride, per side); None: the
    #: able-bodied offset.
    heel_strike_calibration: tuple[float, float] | None = None
    #: How the controller process reaches the bus (set by the runtime from its device).
    bus: CanConfig | None = None
    #: The device reports the simulated truth (phase, torque) beside its readings.
    has_truth: bool = False
    #: The method a replay trial runs: the configured ``[adaptation] method`` (a trial
    #: with replay off runs no_replay).
    replay_method: str = "manifold_replay"

    @property
    def method(self) -> str:
        """The adaptation method this trial runs (the adaptation process's name for it)."""
        return self.replay_method if self.spec.replay else "no_replay"

    #: The bus outlives the trial (set by the runtime from its device): the controller
    #: process keeps it open between trials (controller.hardware.continuity.BusKeeper).
    keep_bus: bool = True

    @property
    def heel_strikes(self) -> HeelStrikeSource:
        return self.spec.source


@dataclass(frozen=True)
class StartTrial:
    plan: TrialPlan
    #: time.monotonic() of the start request, for start.first_tick_ms.
    requested_at: float


@dataclass(frozen=True)
class StopTrial:
    """Fade torque to zero and finish the recording."""


@dataclass(frozen=True)
class Shutdown:
    """End the worker process."""


@dataclass(frozen=True)
class TrialStarted:
    trial_id: int
    first_tick_ms: float


@dataclass(frozen=True)
class TrialEnded:
    trial_id: int
    summary: TrialSummary
    fault: str | None = None
    #: The fault's kind: the runtime decides the trial's end by it, never by its text.
    fault_kind: FaultKind | None = None


@dataclass(frozen=True)
class WorkerError:
    """A worker could not do what it was asked (e.g. the bus did not open)."""

    process: str
    message: str
    trial_id: int | None = None


# --- what the queues and events look like to both sides ---------------------------------
class SendQueue(Protocol):
    """What a sender needs of a ``queue.Queue`` or ``multiprocessing`` queue."""

    def put_nowait(self, obj: Any, /) -> None: ...

    def put(self, obj: Any, block: bool = ..., timeout: float | None = ...) -> None: ...


class RecvQueue(Protocol):
    """What a receiver needs of a ``queue.Queue`` or ``multiprocessing`` queue."""

    def get_nowait(self) -> Any: ...

    def get(self, block: bool = ..., timeout: float | None = ...) -> Any: ...


class Flag(Protocol):
    """A ``threading.Event`` or a ``multiprocessing`` Event."""

    def is_set(self) -> bool: ...

    def set(self) -> None: ...

    def clear(self) -> None: ...

    def wait(self, timeout: float | None = ..., /) -> bool: ...


# --------------------------------------------------------------------------- the exoskeleton


@dataclass
class Reading:
    """What the exoskeleton reported since the last tick (per side: left, right).

    Written by the hardware side (:class:`controller.hardware.exo.CanExoskeleton`, the simulated
    device) and read by the control loop; it lives here, hardware-neutral, so neither
    side imports the other.
    """

    hip_deg: tuple[float, float]
    age_s: tuple[float, float]
    heel_strikes: tuple[bool, bool] = (False, False)
    truth_phase_pct: tuple[float, float] | None = None
    applied_torque_nm: tuple[float, float] = (math.nan, math.nan)
    faults: list[str] = field(default_factory=list)


class Exoskeleton(Protocol):
    """The exoskeleton as the 100 Hz loop sees it: one reading, then both torques."""

    def read(self) -> Reading: ...

    def send(self, torque_nm: tuple[float, float]) -> None: ...
