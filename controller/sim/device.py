"""The simulated exoskeleton as its own OS process, reachable over socketcand on loopback.

Where this sits in the data flow: in simulation (``device = "sim"``) this process *is*
the hardware. It plays one trial of the gait simulator (:mod:`controller.sim.gait`) in
real time, as the patient wearing two simulated AK80-9 motors
(:class:`controller.sim.sim_motor.SimulatedAK80`, which answer the real MIT-mode
frames and enforce the 50 ms CAN watchdog) on a treadmill with a force plate. Motors
and force plate sit on an in-process python-can ``virtual`` channel, which
:class:`controller.sim.socketcand.SocketcandServer` publishes on ``127.0.0.1``; the
controller process connects with python-can's ``socketcand`` interface and runs the same
driver code it runs against the real motors::

    controller process                         device process (this module)
    AK80Driver ── can.Bus("socketcand") ══TCP══ SocketcandServer ── virtual channel
                                                  ├─ SimulatedAK80 left, right
                                                  └─ force plate + truth (100 Hz loop)

Frames the device sends besides the motor replies are those of a lab's foot sensors,
defined (ids, layouts, codecs) in :mod:`controller.hardware.sensors`, which this module
re-exports for its callers: **heel strike** ``0x701``/``0x702`` (a force-plate
treadmill's contact event, on the sample of the simulator's heel strike), **footswitch**
``0x703``/``0x704`` (heel contact on/off of a heel switch per foot, see
:func:`footswitch_events` for its timing) and the simulation-only **truth** ``0x710``
(sent every sample, after the sample's joint state and foot frames, so it marks "sample
k is now current"; the controller records it as ``/sim/truth``, it never feeds the
estimator).

Note for the controller: sensor frames share the motor channel by default, and
:func:`controller.hardware.motor.discard_stale_frames` and ``AK80Driver.command`` drop
every frame that is not a reply. Read the bus once per tick and route each frame
(:func:`parse_sensor_frame`, ``AK80Driver.accept_frame``), or set
``DeviceSpec.sensor_channel`` to put the force plate on a channel of its own.

Each 100 Hz tick (absolute deadlines on ``time.monotonic``): set both motors' joint
state to sample k (hip angle in radians, flexion positive; velocity by backward finite
difference), send the sample's foot-sensor and truth frames, sample the applied torque
and report new watchdog trips. After the last sample the patient holds still (last
angle, zero velocity) and no more sensor frames are sent, until shutdown.

**Serving a lab's bus** (:func:`serve_forever`, ``hipexo sim-device``): the same device,
but the patient stands until a controller enables both motors, then walks for as long as
they stay in motor mode, and stands again after (or walks on: ``walk_between_trials``,
a treadmill kept running). SIGUSR1 to ``hipexo sim-device`` power-cycles its motors
(``power_cycle_turns``); it sends no truth frames (``send_truth``): a lab's bus carries
none. So the hardware path is exercised
exactly as on a lab's bus: bring-up (hw check, zeroing, the direction check against a
relaxed leg, :class:`controller.sim.sim_motor.PendulumLoad`) with the patient
standing, then trials. Walking is generated in chunks that are joined at a left heel
strike, so it never runs out (see :class:`_ContinuousDevice`).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import sys
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from multiprocessing.queues import Queue as MpQueue
from multiprocessing.synchronize import Event as MpEvent
from typing import Any, Final, Protocol

import can
import numpy as np
from numpy.typing import NDArray

from controller.control.gait_events import FootswitchModel
from controller.core.events import EventKind, TrialEvent, check_sequence
from controller.core.tables import HeelStrikeSource
from controller.hardware.ak80_9 import DEFAULT_HOST_ID, SpecialCommand
from controller.hardware.motor import MAX_MOTOR_ID
from controller.hardware.motor_models import MitLimits
from controller.hardware.sensors import (
    DEFAULT_LEFT_FOOTSWITCH_ID,
    DEFAULT_LEFT_HEEL_STRIKE_ID,
    DEFAULT_RIGHT_FOOTSWITCH_ID,
    DEFAULT_RIGHT_HEEL_STRIKE_ID,
    DEFAULT_TRUTH_ID,
    PHASE_SCALE,
    PHASE_UNKNOWN,
    FootswitchFrame,
    HeelStrikeFrame,
    SensorIds,
    Side,
    TruthFrame,
    decode_footswitch,
    decode_heel_strike,
    decode_truth,
    encode_footswitch,
    encode_heel_strike,
    encode_truth,
    parse_sensor_frame,
)
from controller.runtime.workers import (
    NotReady,
    WorkerProcess,
    end_process,
    ignore_stop_signals,
    parent_alive,
)
from controller.sim.events import SWAY_SD_DEG, SWAY_TAU_S, TERMINATION_STEPS, perturb_swing
from controller.sim.gait import (
    DEFAULT_VARIABILITY,
    POPULATIONS,
    SPEED_LIMITS_MPS,
    TASKS,
    ZERO_RESIDUAL_SD_DEG,
    GaitRecording,
    Segment,
    donning_offset_deg,
    make_subject,
    simulate,
)
from controller.sim.sim_motor import PendulumLoad, SimulatedAK80, SimulatedMotorBus
from controller.sim.socketcand import SocketcandServer

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_LEFT_FOOTSWITCH_ID",
    "DEFAULT_LEFT_HEEL_STRIKE_ID",
    "DEFAULT_RIGHT_FOOTSWITCH_ID",
    "DEFAULT_RIGHT_HEEL_STRIKE_ID",
    "DEFAULT_TRUTH_ID",
    "PHASE_SCALE",
    "PHASE_UNKNOWN",
    "DeviceSpec",
    "DeviceStartError",
    "FootswitchFrame",
    "HeelStrikeFrame",
    "TruthFrame",
    "decode_footswitch",
    "decode_heel_strike",
    "decode_truth",
    "encode_footswitch",
    "encode_heel_strike",
    "encode_truth",
    "footswitch_events",
    "parse_sensor_frame",
    "run_device",
    "serve_forever",
    "start_device_process",
    "stop_device_process",
]

SIDES: Final[tuple[Side, Side]] = ("left", "right")

#: The heel switch (FSR under the heel) is the evaluation's, one model for both
#: (:class:`controller.control.gait_events.FootswitchModel`, with its sources): a late bias, a
#: per-donning bias and white jitter against the force plate's initial contact.
FOOTSWITCH: Final = FootswitchModel()
#: The heel leaves the ground (heel rise) at 31 % of the cycle when toe-off is at 62 %,
#: i.e. half-way through stance (J. Perry & J. M. Burnfield, *Gait Analysis*, 2nd ed.,
#: 2010, ch. 4, terminal stance); scaled by each side's own stance fraction.
HEEL_OFF_FRACTION_OF_STANCE: Final = 0.5
#: How often (ticks) the loop checks that its parent is alive: cheap, and 100 ms at
#: 100 Hz is well inside the motors' own watchdog reaction to a dead controller.
PARENT_CHECK_TICKS: Final = 10
#: If the loop falls this far behind its deadlines (a stalled machine), it restarts the
#: schedule from now rather than streaming a burst of catch-up samples.
MAX_BEHIND_S: Final = 0.1
#: Bound on sending one sensor frame onto the virtual bus.
SENSOR_SEND_TIMEOUT_S: Final = 0.005
#: Default wait for the spawned process to simulate the trial and open its port; a
#: spawn start imports numpy, scipy and python-can afresh, seconds on a small machine.
DEFAULT_READY_TIMEOUT_S: Final = 60.0

_MAX_STANDARD_ID: Final = 0x7FF


class EventSink(Protocol):
    """Where the device puts its messages: a ``queue.Queue`` or ``multiprocessing``
    queue (unbounded, so ``put`` never blocks the loop), or anything with ``put``."""

    def put(self, item: Any, /) -> None: ...


class ShutdownFlag(Protocol):
    """A ``threading.Event`` or ``multiprocessing`` Event."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = ...) -> bool: ...


class PowerCycleFlag(Protocol):
    """A ``threading.Event``: set it to power-cycle the motors of :func:`serve_forever`."""

    def is_set(self) -> bool: ...

    def clear(self) -> None: ...


class DeviceStartError(RuntimeError):
    """The device process did not become ready."""


@dataclass(frozen=True)
class DeviceSpec:
    """One simulated trial and how the device publishes it (picklable, for spawn)."""

    population: str
    subject_seed: int
    task: str
    speed_mps: float
    duration_s: float
    #: Trial seed of :func:`controller.sim.gait.simulate` (stride and noise draws).
    seed: int = 0
    incline_deg: float = 0.0
    host: str = "127.0.0.1"
    #: 0: the OS picks a free port; the ready message says which.
    port: int = 0
    #: Name clients open (``< open can0 >``) for the motors.
    channel: str = "can0"
    #: Channel name for force plate and truth frames; None puts them on ``channel``.
    sensor_channel: str | None = None
    left_motor_id: int = 1
    right_motor_id: int = 2
    watchdog_timeout_s: float = 0.05
    rate_hz: float = 100.0
    left_heel_strike_id: int = DEFAULT_LEFT_HEEL_STRIKE_ID
    right_heel_strike_id: int = DEFAULT_RIGHT_HEEL_STRIKE_ID
    truth_id: int = DEFAULT_TRUTH_ID
    left_footswitch_id: int = DEFAULT_LEFT_FOOTSWITCH_ID
    right_footswitch_id: int = DEFAULT_RIGHT_FOOTSWITCH_ID
    #: Footswitch timing error against the force plate (:class:`FootswitchModel`): late
    #: bias, per-donning sd, jitter sd (ms).
    footswitch_bias_ms: float = FOOTSWITCH.bias_ms
    footswitch_donning_sd_ms: float = FOOTSWITCH.donning_sd_ms
    footswitch_jitter_sd_ms: float = FOOTSWITCH.jitter_sd_ms
    #: Hip angle of the standing patient (serve_forever). The simulator's angles are
    #: relative to anatomical neutral, which a standing calibration defines, so 0.
    standing_hip_deg: float = 0.0
    #: Output position error after power-up per side, in rotor turns (a motor reports
    #: ``turns * 360 / gear_ratio`` deg extra until set-zero); serve_forever only.
    power_up_turns: tuple[int, int] = (0, 0)
    #: The simulated motors' model table (ranges, gear): the one the controller's
    #: ``[motors]`` names, so both ends pack the frames alike.
    motor_limits: MitLimits = field(default_factory=MitLimits)
    #: Whole rotor turns each output's reading jumps by when serve_forever's motors are
    #: power-cycled (its ``power_cycle`` flag; ``hipexo sim-device`` on SIGUSR1), and how
    #: long they stay unpowered (:meth:`SimulatedAK80.power_cycle`).
    power_cycle_turns: tuple[int, int] = (1, 0)
    power_cycle_off_s: float = 0.5
    #: Send the simulation-only truth frames. ``hipexo sim-device`` stands in for a lab's
    #: bus, which carries none (the hardware path expects none and would count each one
    #: as a frame nobody expects).
    send_truth: bool = True
    #: serve_forever: once walking, the patient walks on when the motors are disabled (a
    #: treadmill kept running between trials, as clinics and the paper's protocol walk
    #: tasks back to back); False: the patient stops and stands between trials.
    walk_between_trials: bool = False
    #: Length of each walking chunk serve_forever generates.
    chunk_s: float = 120.0
    #: Which donning of the cuffs this is (the clinic counts a new one when the cuff was
    #: re-donned): the per-donning cuff offset (:func:`donning_offset_deg`) and the
    #: standing posture's residual come from it, so a zeroing device and the trial
    #: device after it share them; None keeps the per-trial draw of ``simulate``.
    donning: int | None = None
    #: What the patient does in each walking bout (a trial), by time since the motors
    #: were enabled (controller/core/events.py): stop, walk, trip, speed.
    events: tuple[TrialEvent, ...] = ()

    def __post_init__(self) -> None:
        if self.population not in POPULATIONS:
            raise ValueError(f"population must be one of {POPULATIONS}, got {self.population!r}")
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        # Speed, incline and duration are checked by the simulator's Segment.
        self.segment()
        for name in ("watchdog_timeout_s", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"DeviceSpec.{name} must be finite and > 0, got {value!r}")
        if not 0 <= self.port <= 0xFFFF:
            raise ValueError(f"port must be in 0..65535, got {self.port}")
        if self.sensor_channel == self.channel:
            raise ValueError("sensor_channel must differ from channel (or be None)")
        motor_ids = (self.left_motor_id, self.right_motor_id)
        if not all(1 <= m <= MAX_MOTOR_ID for m in motor_ids) or len(set(motor_ids)) != 2:
            raise ValueError(f"motor ids must be distinct and in 1..{MAX_MOTOR_ID}: {motor_ids}")
        sensor_ids = (
            self.left_heel_strike_id,
            self.right_heel_strike_id,
            self.truth_id,
            self.left_footswitch_id,
            self.right_footswitch_id,
        )
        if not all(0 <= i <= _MAX_STANDARD_ID for i in sensor_ids) or len(set(sensor_ids)) != 5:
            raise ValueError(f"sensor ids must be distinct standard ids: {sensor_ids}")
        self.footswitch()  # the model checks its settings
        if not (math.isfinite(self.power_cycle_off_s) and self.power_cycle_off_s > 0.0):
            raise ValueError(f"power_cycle_off_s must be > 0, got {self.power_cycle_off_s}")
        if not (math.isfinite(self.chunk_s) and self.chunk_s >= 10.0):
            raise ValueError(f"chunk_s must be at least 10 s, got {self.chunk_s}")
        if set(sensor_ids) & {*motor_ids, DEFAULT_HOST_ID}:
            raise ValueError(f"sensor ids {sensor_ids} collide with the motor or host id")
        check_sequence(self.events, "DeviceSpec.events")
        lo, hi = SPEED_LIMITS_MPS[self.task]
        for e in self.events:
            if e.kind == EventKind.SPEED and not lo <= e.speed_mps <= hi:
                raise ValueError(
                    f"speed event {e.speed_mps:g} m/s at {e.at_s:g} s is outside "
                    f"{self.task}'s {lo:g}-{hi:g} m/s"
                )

    def footswitch(self) -> FootswitchModel:
        """This device's heel switches (the evaluation's model, these settings)."""
        return FootswitchModel(
            bias_ms=self.footswitch_bias_ms,
            jitter_sd_ms=self.footswitch_jitter_sd_ms,
            donning_sd_ms=self.footswitch_donning_sd_ms,
            rate_hz=self.rate_hz,
        )

    @property
    def gear_ratio(self) -> float:
        return self.motor_limits.gear_ratio

    def segment(self) -> Segment:
        return Segment(self.task, self.speed_mps, self.duration_s, incline_deg=self.incline_deg)

    def donning_offset(self) -> tuple[float, float] | None:
        """This donning's cuff offset per side (deg), or None (drawn per trial)."""
        if self.donning is None:
            return None
        subject = make_subject(self.population, self.subject_seed)
        off = donning_offset_deg(subject, self.donning, DEFAULT_VARIABILITY)
        return float(off[0]), float(off[1])

    def simulate(self) -> GaitRecording:
        """The trial this spec streams (deterministic: tests compare against it)."""
        subject = make_subject(self.population, self.subject_seed)
        return simulate(
            subject,
            [self.segment()],
            seed=self.seed,
            rate_hz=self.rate_hz,
            donning_offset_deg=self.donning_offset(),
        )

    @property
    def motor_ids(self) -> tuple[int, int]:
        return (self.left_motor_id, self.right_motor_id)

    @property
    def heel_strike_ids(self) -> tuple[int, int]:
        return (self.left_heel_strike_id, self.right_heel_strike_id)

    @property
    def footswitch_ids(self) -> tuple[int, int]:
        return (self.left_footswitch_id, self.right_footswitch_id)

    def sensor_ids(self, source: str = HeelStrikeSource.FORCE_PLATE) -> SensorIds:
        """The ids of this device's sensor frames, truth included, for the controller."""
        return SensorIds(
            left_heel_strike_id=self.left_heel_strike_id,
            right_heel_strike_id=self.right_heel_strike_id,
            left_footswitch_id=self.left_footswitch_id,
            right_footswitch_id=self.right_footswitch_id,
            truth_id=self.truth_id,
            source=HeelStrikeSource.parse(source),
        )


# --------------------------------------------------------------------------- footswitch


def footswitch_events(
    recording: GaitRecording,
    *,
    model: FootswitchModel | None = None,
    seed: int = 0,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Samples on which each heel switch closes (contact on) and opens (contact off).

    Contact on: the simulator's heel strike (the force plate's contact) with the
    timing error of ``model`` (default the evaluation's :class:`FootswitchModel`: one
    bias per donning, jitter per event). Contact off: heel rise, half-way through that
    side's stance (HEEL_OFF_FRACTION_OF_STANCE of its stance fraction of the stride),
    with the same donning's error (:meth:`FootswitchModel.contacts`). Seeded, so the
    same trial gives the same events. Returns ``(on, off)``, each [sample, side].
    """
    n = len(recording)
    rate = recording.rate_hz
    switch = model or FootswitchModel(rate_hz=rate)
    on = np.zeros((n, 2), dtype=bool)
    off = np.zeros((n, 2), dtype=bool)
    for side in range(2):
        hs = recording.heel_strike_indices(side)
        if len(hs) == 0:
            continue
        strides = np.diff(hs).astype(float)
        stride = np.append(strides, strides[-1] if len(strides) else rate)
        stance = recording.subject.sides[side].stance_fraction
        heel_off = hs + HEEL_OFF_FRACTION_OF_STANCE * stance * stride
        closes, opens = switch.contacts(hs, heel_off, n, seed, foot=side)
        on[closes, side] = True
        off[opens, side] = True
    return on, off


# --------------------------------------------------------------------------- device


class _Device:
    """The buses, motors and server of one device, and its streaming loop."""

    def __init__(self, spec: DeviceSpec, recording: GaitRecording) -> None:
        self.spec = spec
        self._load_recording(recording, seed=spec.seed)
        # Virtual channels are per process; a unique name keeps two devices (threads
        # in a test) apart.
        tag = uuid.uuid4().hex[:8]
        self.motor_channel = f"hipexo-device-{os.getpid()}-{tag}-motors"
        self.sensor_virtual_channel = (
            None if spec.sensor_channel is None else f"hipexo-device-{os.getpid()}-{tag}-sensors"
        )
        channels: dict[str, str] = {spec.channel: self.motor_channel}
        if spec.sensor_channel is not None and self.sensor_virtual_channel is not None:
            channels[spec.sensor_channel] = self.sensor_virtual_channel
        self.server = SocketcandServer(channels, host=spec.host, port=spec.port)
        self.motor_bus: can.BusABC | None = None
        self.sensor_bus: can.BusABC | None = None
        self.motors: list[SimulatedAK80] = []
        self.motor_loop: SimulatedMotorBus | None = None
        # Statistics for the summary.
        self.ticks = 0
        self.samples_streamed = 0
        self.late_ticks = 0
        self.resyncs = 0
        self.max_lateness_s = 0.0
        self.sensor_frames_failed = 0
        self.max_abs_torque_nm = [0.0, 0.0]
        self.final_torque_nm = [0.0, 0.0]
        self.trips_reported = [0, 0]
        self.stream_start_s = time.monotonic()

    def _load_recording(
        self, recording: GaitRecording, *, seed: int, first_sample: int = 0
    ) -> None:
        """Per-sample arrays of ``recording``; frames count samples from ``first_sample``."""
        spec = self.spec
        self.recording = recording
        n = len(recording)
        if n < 2:
            raise ValueError(f"the trial has {n} samples; at least 2 are needed")
        self.positions_rad: NDArray[np.float64] = np.radians(recording.hip_deg)
        velocity = np.empty_like(self.positions_rad)
        # Backward difference: what a causal encoder reading would give; the first
        # sample borrows the second's.
        velocity[1:] = np.diff(self.positions_rad, axis=0) * spec.rate_hz
        velocity[0] = velocity[1]
        self.velocities_rad_s: NDArray[np.float64] = velocity
        self.heel_strikes = recording.heel_strike
        self.contact_on, self.contact_off = footswitch_events(
            recording, model=spec.footswitch(), seed=seed
        )
        self.first_sample = first_sample

    def _truth_payload(self, k: int) -> bytes:
        """Sample k's truth frame (made when it is sent: a chunk loads in no time)."""
        phase = self.recording.phase_pct
        return encode_truth(self.first_sample + k, float(phase[k, 0]), float(phase[k, 1]))

    # -- life cycle

    def start(self) -> None:
        try:
            self.motor_bus = can.Bus(interface="virtual", channel=self.motor_channel)
            if self.sensor_virtual_channel is not None:
                self.sensor_bus = can.Bus(interface="virtual", channel=self.sensor_virtual_channel)
            self.motors = [
                self._make_motor(self.motor_bus, side, motor_id)
                for side, motor_id in enumerate(self.spec.motor_ids)
            ]
            for side, motor in enumerate(self.motors):
                motor.set_joint_state(
                    float(self.positions_rad[0, side]), float(self.velocities_rad_s[0, side])
                )
            # One bus object, one receive thread for both motors: each frame read once.
            self.motor_loop = SimulatedMotorBus(self.motor_bus, self.motors)
            self.motor_loop.start()
            self.server.start()
        except BaseException:
            self.stop()
            raise

    def _make_motor(self, bus: can.BusABC, side: int, motor_id: int) -> SimulatedAK80:
        return SimulatedAK80(
            bus, motor_id, self.spec.motor_limits, watchdog_timeout_s=self.spec.watchdog_timeout_s
        )

    def stop(self) -> None:
        """Power down: motors off, clients disconnected, buses closed. Idempotent."""
        for side, motor in enumerate(self.motors):
            self.final_torque_nm[side] = motor.applied_torque_nm
        if self.motor_loop is not None:
            self.motor_loop.stop()
            self.motor_loop = None
            # Like cutting the drive enable: the motors leave motor mode, torque is zero
            # whatever was commanded last. (Each answers on the bus, as firmware does.)
            for motor in self.motors:
                motor.handle_frame(
                    can.Message(
                        arbitration_id=motor.motor_id,
                        data=SpecialCommand.EXIT_MOTOR_MODE.frame,
                        is_extended_id=False,
                    )
                )
        self.server.stop()
        for bus in (self.motor_bus, self.sensor_bus):
            if bus is not None:
                bus.shutdown()
        self.motor_bus = self.sensor_bus = None

    def ready_message(self) -> dict[str, Any]:
        spec = self.spec
        return {
            "kind": "ready",
            "pid": os.getpid(),
            "host": spec.host,
            "port": self.server.port,
            "channel": spec.channel,
            "sensor_channel": spec.sensor_channel or spec.channel,
            "samples": len(self.recording),
            "rate_hz": spec.rate_hz,
            "left_motor_id": spec.left_motor_id,
            "right_motor_id": spec.right_motor_id,
            "heel_strike_ids": {
                "left": spec.left_heel_strike_id,
                "right": spec.right_heel_strike_id,
            },
            "footswitch_ids": {
                "left": spec.left_footswitch_id,
                "right": spec.right_footswitch_id,
            },
            "truth_id": spec.truth_id,
        }

    # -- the real-time loop

    def stream(self, events: EventSink, shutdown: ShutdownFlag, parent_pid: int) -> str:
        """Run until ``shutdown`` or the parent's death; returns which ("shutdown",
        "parent_died")."""
        period_s = 1.0 / self.spec.rate_hz
        n = len(self.recording)
        self.stream_start_s = time.monotonic()
        next_deadline = self.stream_start_s
        k = 0
        if shutdown.is_set():
            return "shutdown"
        while True:
            lateness_s = time.monotonic() - next_deadline
            self.max_lateness_s = max(self.max_lateness_s, lateness_s)
            if lateness_s > period_s:
                self.late_ticks += 1
            if k < n:
                self._stream_sample(k)
                k += 1
                self.samples_streamed = k
                if k == n:
                    self._hold_still()
                    events.put(
                        {
                            "kind": "recording_finished",
                            "samples": n,
                            "time_s": time.monotonic() - self.stream_start_s,
                        }
                    )
            self._sample_torque()
            self._report_watchdog_trips(events)
            self.ticks += 1
            if self.ticks % PARENT_CHECK_TICKS == 0 and not parent_alive(parent_pid):
                logger.error("sim device: parent process %d died; stopping", parent_pid)
                return "parent_died"
            next_deadline += period_s
            now = time.monotonic()
            if now - next_deadline > MAX_BEHIND_S:
                self.resyncs += 1
                logger.warning(
                    "sim device: %.0f ms behind schedule; restarting it from now",
                    (now - next_deadline) * 1e3,
                )
                next_deadline = now
            if shutdown.wait(max(next_deadline - now, 0.0)):
                return "shutdown"

    def _stream_sample(self, k: int) -> None:
        for side, motor in enumerate(self.motors):
            motor.set_joint_state(
                float(self.positions_rad[k, side]), float(self.velocities_rad_s[k, side])
            )
        self._send_foot_frames(k)
        self._send_sensor(self.spec.truth_id, self._truth_payload(k))

    def _send_foot_frames(self, k: int) -> None:
        sample = self.first_sample + k
        for side in range(2):
            if self.heel_strikes[k, side]:
                self._send_sensor(self.spec.heel_strike_ids[side], encode_heel_strike(sample))
            # Off before on: a switch that opens and closes on one sample ends closed.
            if self.contact_off[k, side]:
                self._send_sensor(self.spec.footswitch_ids[side], encode_footswitch(sample, False))
            if self.contact_on[k, side]:
                self._send_sensor(self.spec.footswitch_ids[side], encode_footswitch(sample, True))

    def _hold_still(self) -> None:
        for side, motor in enumerate(self.motors):
            motor.set_joint_state(float(self.positions_rad[-1, side]), 0.0)

    def _send_sensor(self, can_id: int, data: bytes) -> None:
        bus = self.sensor_bus if self.sensor_bus is not None else self.motor_bus
        assert bus is not None
        if self.sensor_bus is not None:
            # Nobody else reads this bus object: drop what clients sent to it, so its
            # queue stays empty.
            while self.sensor_bus.recv(timeout=0.0) is not None:
                pass
        try:
            bus.send(
                can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                timeout=SENSOR_SEND_TIMEOUT_S,
            )
        except can.CanError:
            self.sensor_frames_failed += 1
            logger.exception("sim device: sensor frame 0x%03X not sent", can_id)

    def _sample_torque(self) -> None:
        # Torque changes only on a command, a joint-state update or a watchdog trip;
        # sampled once per tick after the joint-state update, this sees every command
        # of a controller that sends one per tick.
        for side, motor in enumerate(self.motors):
            self.max_abs_torque_nm[side] = max(
                self.max_abs_torque_nm[side], abs(motor.applied_torque_nm)
            )

    def _report_watchdog_trips(self, events: EventSink) -> None:
        for side, motor in enumerate(self.motors):
            trips = motor.timeout_events
            for trip in trips[self.trips_reported[side] :]:
                events.put(
                    {
                        "kind": "watchdog_timeout",
                        "motor_id": motor.motor_id,
                        "side": SIDES[side],
                        "since_last_command_ms": trip.since_last_command_s * 1e3,
                        "time_s": trip.time_s - self.stream_start_s,
                        # time.monotonic() of the trip: CLOCK_MONOTONIC is one clock for
                        # every process of the machine, so the controller can compare.
                        "monotonic_s": trip.time_s,
                        "sample": max(self.samples_streamed - 1, 0),
                    }
                )
            self.trips_reported[side] = len(trips)

    def summary(self, reason: str) -> dict[str, Any]:
        return {
            "kind": "device_summary",
            "reason": reason,
            "ticks": self.ticks,
            "samples": len(self.recording),
            "samples_streamed": self.samples_streamed,
            "late_ticks": self.late_ticks,
            "resyncs": self.resyncs,
            "max_lateness_ms": self.max_lateness_s * 1e3,
            "watchdog_timeouts": sum(self.trips_reported),
            "watchdog_timeouts_by_side": dict(zip(SIDES, self.trips_reported, strict=True)),
            "max_abs_applied_torque_nm": dict(zip(SIDES, self.max_abs_torque_nm, strict=True)),
            "final_applied_torque_nm": dict(zip(SIDES, self.final_torque_nm, strict=True)),
            "malformed_motor_frames": sum(motor.malformed_frames for motor in self.motors),
            "sensor_frames_failed": self.sensor_frames_failed,
            "socketcand": asdict(self.server.stats()),
        }


#: Gait initiation and termination as a blend between standing and walking over this
#: long (a stand-in for the first and last steps, which the simulator does not model).
WALK_RAMP_S: Final = 1.0
#: Walking chunks are joined over this long (see _ContinuousDevice._next_chunk).
JOIN_BLEND_S: Final = 0.3


def standing_rad(spec: DeviceSpec, side: int) -> float:
    """What a motor reads with the patient standing: anatomical neutral
    (``spec.standing_hip_deg``) plus that side's cuff fit offset
    (:func:`controller.sim.gait.make_subject`) and, with ``spec.donning``, this donning's
    cuff offset and the standing posture's residual (quiet-stance sway,
    :data:`ZERO_RESIDUAL_SD_DEG`); the walking angles carry the same fit and donning
    offsets, so zeroing at donning removes them, to within the residual."""
    subject = make_subject(spec.population, spec.subject_seed)
    deg = spec.standing_hip_deg + subject.sides[side].fit_offset_deg
    donning = spec.donning_offset()
    if donning is not None and spec.donning is not None:
        rng = np.random.default_rng([spec.subject_seed, spec.donning, 0x2E50])
        deg += donning[side] + float(rng.standard_normal(2)[side]) * ZERO_RESIDUAL_SD_DEG
    return math.radians(deg)


class _ContinuousDevice(_Device):
    """The device of :func:`serve_forever`: stands, walks while both motors are enabled.

    Standing: the patient's legs hang relaxed on the motors (each motor carries a
    :class:`PendulumLoad` about the standing angle), so a torque moves the hip as on a
    person; no foot events are sent (both heels stay down) and truth frames say
    "unknown". Walking: chunks of ``spec.chunk_s`` seconds of the simulator, each cut
    from its first to its last left heel strike and generated with the next seed, so
    chunk k+1 starts on the heel strike chunk k ends on (the hip angles of one person at
    the same event differ by that person's stride-to-stride variability only). Starting
    and stopping blend between standing and walking over ``WALK_RAMP_S``.
    """

    def __init__(self, spec: DeviceSpec, commands: Any | None = None) -> None:
        self.chunk_index = 0
        self.samples_total = 0
        self.spec = spec
        #: The belt speed the patient walks at (a ``speed`` event changes it).
        self.speed_mps = spec.speed_mps
        #: Live patient actions (``(kind, speed_mps)``, e.g. from ``POST /api/sim/patient``),
        #: read with ``get_nowait`` once a tick; None: only the spec's events.
        self.commands = commands
        self.bout_start = 0
        self._pending: list[TrialEvent] = []
        self.term_start = self.term_end = 0
        self._speed_switch = False
        self.patient_actions: list[dict[str, Any]] = []
        self._sway_a = math.exp(-(1.0 / spec.rate_hz) / SWAY_TAU_S)
        self._sway_step = SWAY_SD_DEG * math.sqrt(1.0 - self._sway_a**2)
        self._sway_rng = np.random.default_rng([spec.subject_seed, spec.seed, 0x5A7])
        self._sway_deg = [0.0, 0.0]
        super().__init__(spec, self._chunk(0))
        self.state = "standing"
        self.join_offset = np.zeros(2)
        self.join_k = 0
        self.walk_k = 0
        self.ramp_k = 0
        self.ramp_from = np.zeros(2)
        self.bouts = 0
        self.power_cycles = 0
        self.rest_rad = [standing_rad(spec, side) for side in (0, 1)]
        self._prepared: tuple[int, GaitRecording] | None = None
        self._prepared_speed = spec.speed_mps
        self._prepare(1)

    def _chunk(self, index: int) -> GaitRecording:
        spec = self.spec
        segment = Segment(spec.task, self.speed_mps, spec.chunk_s, incline_deg=spec.incline_deg)
        subject = make_subject(spec.population, spec.subject_seed)
        rec = simulate(
            subject,
            [segment],
            seed=spec.seed + index,
            rate_hz=spec.rate_hz,
            donning_offset_deg=spec.donning_offset(),
        )
        hs = rec.heel_strike_indices(0)
        a, b = (int(hs[0]), int(hs[-1])) if len(hs) >= 2 else (0, len(rec))
        return GaitRecording(
            time_s=rec.time_s[a:b] - rec.time_s[a],
            hip_deg=rec.hip_deg[a:b],
            phase_pct=rec.phase_pct[a:b],
            heel_strike=rec.heel_strike[a:b],
            speed_mps=rec.speed_mps[a:b],
            incline_deg=rec.incline_deg[a:b],
            task=rec.task[a:b],
            subject=rec.subject,
            rate_hz=rec.rate_hz,
            meta=dict(rec.meta),
        )

    def _prepare(self, index: int) -> None:
        """Simulate chunk ``index`` on a thread, ahead of when it is needed."""

        speed = self.speed_mps

        def run() -> None:
            self._prepared = (index, self._chunk(index))
            self._prepared_speed = speed

        self._prepared = None
        self._preparer = threading.Thread(target=run, name="sim-chunk", daemon=True)
        self._preparer.start()

    def _next_chunk(self) -> None:
        """Walk on into the next chunk. It was simulated ahead (``_prepare``): the
        simulator takes a tenth of a second of CPU per 2-minute chunk, which in the
        streaming thread would hold back the motors' replies just as a controller
        enables them (the start of every walking bout)."""
        previous_end = self.positions_rad[-1].copy() if self.walk_k > 0 else None
        self.chunk_index += 1
        self._preparer.join()
        prepared = self._prepared
        if prepared is None or prepared[0] != self.chunk_index:  # pragma: no cover
            prepared = (self.chunk_index, self._chunk(self.chunk_index))
        self._load_recording(
            prepared[1],
            seed=self.spec.seed + self.chunk_index,
            first_sample=self.samples_total,
        )
        self._prepare(self.chunk_index + 1)
        self.walk_k = 0
        # Chunks join at a left heel strike, where the right hip's angle still differs
        # by that side's stride-to-stride variability (a few degrees): the difference is
        # blended out over JOIN_BLEND_S instead of jumping.
        self.join_offset = (
            np.zeros(2) if previous_end is None else previous_end - self.positions_rad[0]
        )
        self.join_k = 0

    def _make_motor(self, bus: can.BusABC, side: int, motor_id: int) -> SimulatedAK80:
        spec = self.spec
        return SimulatedAK80(
            bus,
            motor_id,
            spec.motor_limits,
            watchdog_timeout_s=spec.watchdog_timeout_s,
            load=PendulumLoad(rest_rad=standing_rad(spec, side)),
            power_up_offset_rad=spec.power_up_turns[side] * 2.0 * math.pi / spec.gear_ratio,
        )

    def start(self) -> None:
        super().start()
        for motor in self.motors:
            motor.set_joint_state(self.rest_rad[self.motors.index(motor)], 0.0)

    def stream(
        self,
        events: EventSink,
        shutdown: ShutdownFlag,
        parent_pid: int | None,
        power_cycle: PowerCycleFlag | None = None,
    ) -> str:
        period_s = 1.0 / self.spec.rate_hz
        ramp_n = max(1, round(WALK_RAMP_S * self.spec.rate_hz))
        self.stream_start_s = time.monotonic()
        next_deadline = self.stream_start_s
        unknown = encode_truth(0, math.nan, math.nan)[4:]
        while not shutdown.is_set():
            lateness_s = time.monotonic() - next_deadline
            self.max_lateness_s = max(self.max_lateness_s, lateness_s)
            if lateness_s > period_s:
                self.late_ticks += 1
            if power_cycle is not None and power_cycle.is_set():
                power_cycle.clear()
                self._power_cycle(events)
            enabled = all(motor.in_motor_mode for motor in self.motors)
            bout = ("walking", "terminating", "paused")
            if self.state == "standing" and enabled:
                self.bout_start, self._pending = self.samples_total, list(self.spec.events)
                self._start_walking()
                self.bouts += 1
                events.put({"kind": "walking", "bout": self.bouts, "sample": self.samples_total})
            elif self.state in bout and not enabled and not self.spec.walk_between_trials:
                self.state, self.ramp_k = "stopping", 0
                self.ramp_from = np.array([m.joint_position_rad for m in self.motors])
                events.put({"kind": "standing", "sample": self.samples_total})
            if self.state in bout:
                self._patient(events)
            if self.state == "walking":
                self._walk_tick(ramp_n)
            elif self.state == "terminating":
                self._terminate_tick(events)
            elif self.state == "stopping":
                w = _smoothstep(self.ramp_k / ramp_n)
                self.ramp_k += 1
                for side, motor in enumerate(self.motors):
                    rest = self.rest_rad[side]
                    target = self.ramp_from[side] + w * (rest - self.ramp_from[side])
                    motor.set_joint_state(float(target), 0.0)
                if self.ramp_k > ramp_n:
                    self.state = "standing"
            else:
                for motor in self.motors:
                    motor.step_load(period_s)
                if self.state == "paused":
                    self._sway()
            if self.state not in ("walking", "terminating") and self.spec.send_truth:
                sample = self.samples_total.to_bytes(4, "little")
                self._send_sensor(self.spec.truth_id, sample + unknown)
            self.samples_total += 1
            self.samples_streamed = self.samples_total
            self._sample_torque()
            self._report_watchdog_trips(events)
            self.ticks += 1
            if self.ticks % PARENT_CHECK_TICKS == 0 and not parent_alive(parent_pid):
                return "parent_died"
            next_deadline += period_s
            now = time.monotonic()
            if now - next_deadline > MAX_BEHIND_S:
                self.resyncs += 1
                next_deadline = now
            if shutdown.wait(max(next_deadline - now, 0.0)):
                break
        return "shutdown"

    # -- what the patient does (controller/core/events.py, modelled as in controller/sim/events.py)

    def _start_walking(self) -> None:
        """Walk from where the hips are: a new chunk, blended in over ``WALK_RAMP_S``."""
        self.state, self.ramp_k = "walking", 0
        self.ramp_from = np.array([m.joint_position_rad for m in self.motors])
        self._next_chunk()

    def _patient(self, events: EventSink) -> None:
        """The spec's events that are due (by time since the motors were enabled) and the
        live actions asked for."""
        t_s = (self.samples_total - self.bout_start) / self.spec.rate_hz
        while self._pending and self._pending[0].at_s <= t_s:
            e = self._pending.pop(0)
            self._act(e.kind, e.speed_mps, events)
        if self.commands is None:
            return
        try:
            kind, speed = self.commands.get_nowait()
        except Exception:  # queue.Empty, or a queue closed with its owner
            return
        self._act(str(kind), float(speed), events)

    def _act(self, kind: str, speed: float, events: EventSink) -> None:
        done = False
        if kind == EventKind.STOP and self.state == "walking":
            # Termination over two steps: to the second heel strike from now.
            k, hs = self.walk_k, self.heel_strikes
            steps = np.flatnonzero(hs[k + 1 :].any(axis=1))
            n_term = round(1.5 * self.spec.rate_hz)
            end = k + 1 + int(steps[TERMINATION_STEPS - 1]) if len(steps) >= 2 else k + n_term
            self.term_start, self.term_end = k, min(end, len(self.recording) - 1)
            self.state, done = "terminating", True
        elif kind == EventKind.WALK and self.state == "paused":
            self._start_walking()
            done = True
        elif kind == EventKind.TRIP and self.state == "walking":
            if perturb_swing(self.recording, self.walk_k) is not None:
                self._load_recording(
                    self.recording,
                    seed=self.spec.seed + self.chunk_index,
                    first_sample=self.first_sample,
                )
                done = True
        elif kind == EventKind.SPEED and speed > 0 and speed != self.speed_mps:
            lo, hi = SPEED_LIMITS_MPS[self.spec.task]
            if lo <= speed <= hi:
                self.speed_mps, self._speed_switch, done = speed, True, True
        record = {"kind": "patient", "action": kind, "done": done, "sample": self.samples_total}
        if kind == EventKind.SPEED:
            record["speed_mps"] = speed
        self.patient_actions.append(record)
        events.put(record)

    def _sway(self) -> None:
        """Quiet-stance sway of the paused patient (controller/sim/events.py: SWAY_SD_DEG,
        SWAY_TAU_S), added to each leg's state: a standing patient's hips are never still
        to the bit (and a frozen encoder is told by that)."""
        a = self._sway_a
        for side, motor in enumerate(self.motors):
            new = a * self._sway_deg[side] + self._sway_rng.normal(0.0, self._sway_step)
            delta = math.radians(new - self._sway_deg[side])
            self._sway_deg[side] = new
            motor.set_joint_state(motor.joint_position_rad + delta, motor.joint_velocity_rad_s)

    def _terminate_tick(self, events: EventSink) -> None:
        """One tick of gait termination: the walk blends into standing by the last step."""
        k = self.walk_k
        span = max(self.term_end - self.term_start, 1)
        w = _smoothstep((k - self.term_start) / span)
        join_n = max(1, round(JOIN_BLEND_S * self.spec.rate_hz))
        join = max(0.0, 1.0 - self.join_k / join_n)
        self.join_k += 1
        for side, motor in enumerate(self.motors):
            walk = float(self.positions_rad[k, side] + join * self.join_offset[side])
            pos = walk + w * (self.rest_rad[side] - walk)
            motor.set_joint_state(pos, (1.0 - w) * float(self.velocities_rad_s[k, side]))
        self._send_foot_frames(k)
        if self.spec.send_truth:
            self._send_sensor(self.spec.truth_id, self._truth_payload(k))
        self.walk_k += 1
        if k >= self.term_end or self.walk_k >= len(self.recording):
            self.state = "paused"  # standing, motors enabled: the legs hang on them
            events.put({"kind": "paused", "sample": self.samples_total})

    def _walk_tick(self, ramp_n: int) -> None:
        if self.walk_k >= len(self.recording):
            self._next_chunk()
        elif self._speed_switch and self.heel_strikes[self.walk_k, 0]:
            # A new belt speed: walk on at it from this left heel strike, once the
            # chunk at that speed is ready (the stream never waits for one).
            if self._preparer.is_alive():
                pass
            elif self._prepared_speed != self.speed_mps:
                self._prepare(self.chunk_index + 1)
            else:
                self._speed_switch = False
                self._next_chunk()
        k = self.walk_k
        w = _smoothstep(self.ramp_k / ramp_n)
        self.ramp_k += 1
        join_n = max(1, round(JOIN_BLEND_S * self.spec.rate_hz))
        join = max(0.0, 1.0 - self.join_k / join_n)
        self.join_k += 1
        for side, motor in enumerate(self.motors):
            walk = float(self.positions_rad[k, side] + join * self.join_offset[side])
            pos = self.ramp_from[side] + w * (walk - self.ramp_from[side])
            motor.set_joint_state(pos, w * float(self.velocities_rad_s[k, side]))
        self._send_foot_frames(k)
        if self.spec.send_truth:
            self._send_sensor(self.spec.truth_id, self._truth_payload(k))
        self.walk_k += 1

    def _power_cycle(self, events: EventSink) -> None:
        spec = self.spec
        for side, motor in enumerate(self.motors):
            motor.power_cycle(spec.power_cycle_off_s, spec.power_cycle_turns[side])
        self.power_cycles += 1
        logger.warning(
            "sim device: motors power-cycled (%.1f s off, rotor turns %s)",
            spec.power_cycle_off_s,
            spec.power_cycle_turns,
        )
        events.put({"kind": "power_cycle", "sample": self.samples_total})


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def serve_forever(
    spec: DeviceSpec,
    shutdown: ShutdownFlag,
    ready: EventSink | None = None,
    events: EventSink | None = None,
    power_cycle: PowerCycleFlag | None = None,
    commands: Any | None = None,
) -> dict[str, Any]:
    """Serve the simulated exoskeleton on ``spec.host:spec.port`` until ``shutdown``.

    ``hipexo sim-device`` runs this in its main thread. The patient stands until a
    controller enables both motors and walks while they stay enabled (see
    :class:`_ContinuousDevice`); ``spec.duration_s`` is not used (each walking chunk
    is ``spec.chunk_s`` long). Puts the ready message on ``ready`` once clients can
    connect; ``events`` gets walking/standing changes and watchdog trips. Setting
    ``power_cycle`` power-cycles both motors (``spec.power_cycle_turns``,
    ``spec.power_cycle_off_s``; the flag is cleared when done). Returns the device
    summary.
    """
    sink: EventSink = events if events is not None else _NullSink()
    # This process answers the motors' frames in real time: a CPU-bound stretch (a
    # walking chunk being simulated) yields the interpreter every 1 ms, not every 5 ms,
    # so a reply never waits long behind it.
    sys.setswitchinterval(0.001)
    device = _ContinuousDevice(spec, commands)
    device.start()
    try:
        if ready is not None:
            ready.put(device.ready_message())
        reason = device.stream(sink, shutdown, None, power_cycle)
    finally:
        device.stop()
    summary = device.summary(reason)
    summary["walking_bouts"] = device.bouts
    summary["power_cycles"] = device.power_cycles
    summary["patient_actions"] = device.patient_actions[-50:]
    return summary


class _NullSink:
    def put(self, item: Any, /) -> None:
        pass


def run_device(
    spec: DeviceSpec,
    ready: EventSink,
    events: EventSink,
    shutdown: ShutdownFlag,
    *,
    parent_pid: int | None = None,
) -> None:
    """Simulate the trial, serve it over socketcand, stream it in real time until
    ``shutdown`` is set (or the parent process dies).

    Usable as a thread target (tests) or a process target (production, via
    :func:`start_device_process`). Puts one message on ``ready``: ``{"kind": "ready",
    "port": ..., ...}`` once clients can connect, or ``{"kind": "error", "error": ...}``
    if setting up failed (and then raises). Puts on ``events``: ``recording_finished``
    after the last sample, one ``watchdog_timeout`` per trip of a motor's watchdog, and
    at the end one ``device_summary`` (not after the parent died: nobody reads it).

    ``parent_pid``: the process whose death ends the device; by default the parent at
    the time of the call. :func:`start_device_process` passes its own pid, because a
    parent that dies while the child is still starting up leaves ``os.getppid()``
    already pointing at the adopting process when this function runs.
    """
    watched_pid = os.getppid() if parent_pid is None else parent_pid
    if not parent_alive(watched_pid):
        logger.error("sim device: parent process %d died before the device started", watched_pid)
        return
    try:
        device = _Device(spec, spec.simulate())
        device.start()
    except BaseException as error:
        ready.put({"kind": "error", "error": f"{type(error).__name__}: {error}"})
        raise
    reason = "error"
    try:
        ready.put(device.ready_message())
        reason = device.stream(events, shutdown, watched_pid)
    except BaseException as error:
        device.stop()
        summary = device.summary(reason)
        summary["error"] = f"{type(error).__name__}: {error}"
        events.put(summary)
        raise
    device.stop()
    logger.info("sim device: %s after %d ticks", reason, device.ticks)
    if reason == "parent_died":
        # Nobody will read the queues; do not let interpreter exit wait on them.
        for sink in (ready, events):
            cancel = getattr(sink, "cancel_join_thread", None)
            if callable(cancel):
                cancel()
        return
    events.put(device.summary(reason))


def _device_process_main(
    spec: DeviceSpec,
    ready: EventSink,
    events: EventSink,
    shutdown: ShutdownFlag,
    parent_pid: int,
) -> None:
    # Ctrl-C in a terminal reaches the whole process group. The controller answers it
    # by fading torque to zero, which needs the motors to keep answering; the parent
    # ends the device with ``shutdown`` once that is done (or dies, which is seen too).
    ignore_stop_signals()  # the runtime decides when we stop
    run_device(spec, ready, events, shutdown, parent_pid=parent_pid)


def start_device_process(
    spec: DeviceSpec,
    ctx: BaseContext | None = None,
    *,
    ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S,
) -> tuple[BaseProcess, int, MpQueue[dict[str, Any]], MpEvent]:
    """Start the device in its own OS process and wait until its port is open.

    ``ctx`` defaults to the ``spawn`` context (no inherited threads or buses from the
    parent). Returns ``(process, port, events, shutdown)``: connect to
    ``spec.host:port``, read :func:`run_device`'s events from ``events``, and end the
    device with :func:`stop_device_process` (or ``shutdown.set()`` and ``join``).
    Raises :class:`DeviceStartError` if the process fails or is not ready within
    ``ready_timeout_s``.
    """
    context = ctx if ctx is not None else multiprocessing.get_context("spawn")
    ready: MpQueue[dict[str, Any]] = context.Queue()
    events: MpQueue[dict[str, Any]] = context.Queue()
    shutdown = context.Event()
    # Ended with its parent on a normal exit (daemon); a crash of the parent is seen by
    # the device's own parent check.
    worker = WorkerProcess(
        context,
        _device_process_main,
        (spec, ready, events, shutdown, os.getpid()),
        "hipexo-sim-device",
    ).start()
    process: BaseProcess = worker.process
    try:
        try:
            message: dict[str, Any] = worker.wait_for(ready, ready_timeout_s, 0.1)
        except NotReady as exc:
            if exc.cause == "exited":
                raise DeviceStartError(
                    f"sim device process exited with code {exc.exitcode} before it was ready"
                ) from None
            raise DeviceStartError(
                f"sim device process not ready within {ready_timeout_s:.0f} s"
            ) from None
        if message.get("kind") != "ready":
            raise DeviceStartError(f"sim device process failed: {message.get('error', message)}")
    except BaseException:
        stop_device_process(process, shutdown)
        raise
    finally:
        ready.close()
    logger.info("sim device process %s ready on port %d", process.pid, message["port"])
    return process, int(message["port"]), events, shutdown


def stop_device_process(
    process: BaseProcess, shutdown: MpEvent, *, timeout_s: float = 5.0
) -> int | None:
    """Ask the device to stop, wait for it, end it (SIGTERM, then SIGKILL) if it does
    not; its exit code."""
    shutdown.set()
    process.join(timeout_s)
    if process.is_alive():
        logger.error("sim device process %s did not stop; terminating it", process.pid)
        end_process(process, grace_s=1.0, reap_s=1.0)
    return process.exitcode
