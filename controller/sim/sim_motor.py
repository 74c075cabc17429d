"""A simulated CubeMars AK-series motor (AK80-9 by default) answering real MIT-mode frames.

The model is its table: pass the :class:`~controller.hardware.motor_models.MitLimits`
of any model of :data:`~controller.hardware.motor_models.MOTOR_MODELS` (its ranges
scale the frames, its gear ratio sets a rotor turn) and it behaves as that model.

In simulation this is the motor at each hip: it listens on a python-can bus for frames
to its id, decodes them with the codec of :mod:`controller.hardware.ak80_9`, applies the
MIT law ``t = kp (p_des - p) + kd (v_des - v) + t_ff`` (clamped to the torque range) to
the joint state the simulated patient supplies through :meth:`SimulatedAK80.set_joint_state`,
and answers every frame with a reply frame, as the firmware does. The patient model reads
:attr:`SimulatedAK80.applied_torque_nm` back. So the controller's driver cannot tell it
from the hardware, and the same driver code is tested against it.

Like a real driver board it enforces a CAN watchdog: in motor mode, when no command has
arrived for more than ``watchdog_timeout_s`` (50 ms by default), the applied torque drops
to zero until the next command, and the moment is recorded in
:attr:`SimulatedAK80.timeout_events`. While an error code is injected the output is off
(a modelling choice: a driver that reports a fault is assumed to have cut its output, so
a test cannot pass because torque kept flowing through a faulted motor).

Two ways to run it:

* **background**: :meth:`SimulatedAK80.start` / :meth:`~SimulatedAK80.stop` (or ``with``)
  run a receive loop on a thread that also checks the watchdog every poll interval;
* **stepped**: :meth:`SimulatedAK80.process_pending` handles every frame already queued
  and then checks the watchdog, with time read from the injectable ``clock``, so tests
  are deterministic.

Several simulated motors sharing one bus object (one CAN adapter or connection) are run
by :class:`SimulatedMotorBus`, which reads each frame once and hands it to its motor.

**A leg on the motor.** While the simulated patient walks, the joint state comes from the
gait simulator and the motor's torque does not move it (the recorded trajectory is
replayed). For bring-up the joint must answer the motor instead: with a
:class:`PendulumLoad` attached, :meth:`SimulatedAK80.step_load` integrates the relaxed leg
as a rigid pendulum about the hip, ``I θ'' = τ - b θ' - k (θ - θ_rest)``, so a torque
pulse of the direction check moves the encoder the way it moves a real leg (see
:class:`PendulumLoad` for the numbers and their sources).

**Ways real motors fail**, each an option of :class:`SimulatedAK80` so the hardware path
is tested against them: ``servo_mode`` (a motor left in CubeMars servo mode, which
speaks extended-id frames only, so it is powered but silent to MIT-mode frames),
``ignores_enter`` (it answers but does not enter motor mode: no reply to the enter
frame, set-points not applied), ``power_up_offset_rad`` (the output position after
power-up is off by a rotor turn until set-zero, the single-turn rotor encoder's
ambiguity behind a 9:1 gear) and ``encoder_sign`` (encoder counting against the torque
direction, a firmware setting).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Final, Self

import can

from controller.hardware.ak80_9 import (
    DEFAULT_HOST_ID,
    FrameError,
    MitCommand,
    MotorError,
    SpecialCommand,
    decode_command,
    encode_reply,
    parse_special,
)
from controller.hardware.motor import MotorState, check_motor_id
from controller.hardware.motor_models import MitLimits

logger = logging.getLogger(__name__)

#: The CAN timeout of the motor driver (CubeMars firmware cuts torque after missed commands).
DEFAULT_WATCHDOG_TIMEOUT_S: Final = 0.050
#: Receive timeout of the background loop, hence how late the watchdog can notice.
DEFAULT_POLL_INTERVAL_S: Final = 0.001
#: Bound on sending a reply, so a full transmit queue cannot stall the receive loop.
REPLY_SEND_TIMEOUT_S: Final = 0.005


@dataclass(frozen=True)
class PendulumLoad:
    """The relaxed leg as a rigid pendulum about the hip (for bring-up in simulation).

    Numbers for a 75 kg, 1.75 m adult from Winter's anthropometric table (D. A. Winter,
    *Biomechanics and Motor Control of Human Movement*, 4th ed., 2009, table 4.1, "total
    leg": mass 0.161 of body mass, centre of mass 0.447 and radius of gyration about the
    proximal end 0.560 of the greater-trochanter-to-malleolus length, taken as 0.49 of
    height): ``I = 0.161 * 75 * (0.560 * 0.86)**2 = 2.8 kg m^2`` about the hip and gravity
    stiffness ``k = m g d = 0.161 * 75 * 9.81 * 0.447 * 0.86 = 45 N m/rad`` for small
    angles (natural frequency 4 rad/s, a 1.6 s swing period). Damping ``b`` gives a
    damping ratio of 0.3, a round value for a relaxed leg swinging freely; the direction
    check needs only the sign and size of the first motion, which the inertia sets. The
    leg rests at ``rest_rad`` (the standing posture).
    """

    inertia_kg_m2: float = 2.8
    stiffness_nm_per_rad: float = 45.0
    damping_nm_s_per_rad: float = 6.7
    rest_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("inertia_kg_m2", "stiffness_nm_per_rad", "damping_nm_s_per_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"PendulumLoad.{name} must be finite and >= 0, got {value!r}")
        if self.inertia_kg_m2 <= 0.0:
            raise ValueError("PendulumLoad.inertia_kg_m2 must be > 0")


#: Integration step of :meth:`SimulatedAK80.step_load` (semi-implicit Euler; the
#: pendulum's period is 1.6 s, so 1 ms is far inside stability and accuracy limits).
LOAD_SUBSTEP_S: Final = 0.001


@dataclass(frozen=True)
class WatchdogTimeout:
    """One watchdog trip: torque went to zero at ``time_s`` (on the motor's clock)."""

    time_s: float
    #: Silence that caused it: ``time_s`` minus the time of the last command.
    since_last_command_s: float


class SimulatedAK80:
    """One simulated AK80-9 on ``bus`` (which the caller owns and shuts down).

    ``clock`` returns seconds on a monotonic scale; tests inject a fake one. The reply
    goes out on ``reply_id`` (the host id, as mini-cheetah-lineage firmware does).
    Thread-safe: the receive loop and the patient model may call it concurrently.
    """

    def __init__(
        self,
        bus: can.BusABC,
        motor_id: int,
        limits: MitLimits | None = None,
        *,
        watchdog_timeout_s: float = DEFAULT_WATCHDOG_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        reply_id: int = DEFAULT_HOST_ID,
        temperature_c: float = 30.0,
        load: PendulumLoad | None = None,
        power_up_offset_rad: float = 0.0,
        encoder_sign: float = 1.0,
        servo_mode: bool = False,
        ignores_enter: bool = False,
    ) -> None:
        check_motor_id(motor_id)
        if not (math.isfinite(watchdog_timeout_s) and watchdog_timeout_s > 0.0):
            raise ValueError(f"watchdog_timeout_s must be finite and > 0, got {watchdog_timeout_s}")
        self._bus = bus
        self._motor_id = motor_id
        self._limits = limits if limits is not None else MitLimits()
        self._watchdog_timeout_s = watchdog_timeout_s
        self._clock = clock
        self._reply_id = reply_id
        # Re-entrant: the public readers evaluate the watchdog, which takes the lock too.
        self._lock = threading.RLock()
        self._temperature_c = temperature_c
        if encoder_sign not in (1.0, -1.0):
            raise ValueError(f"encoder_sign must be 1.0 or -1.0, got {encoder_sign!r}")
        if not math.isfinite(power_up_offset_rad):
            raise ValueError(f"power_up_offset_rad must be finite, got {power_up_offset_rad!r}")
        self._load = load
        self._encoder_sign = encoder_sign
        self._servo_mode = servo_mode
        self._ignores_enter = ignores_enter
        self._joint_position_rad = load.rest_rad if load is not None else 0.0
        self._joint_velocity_rad_s = 0.0
        # Reported position = encoder_sign * (joint - zero offset): a power-up offset
        # stays until the first set-zero.
        self._zero_offset_rad = -power_up_offset_rad * encoder_sign
        self._in_motor_mode = False
        self._command: MitCommand | None = None
        self._last_command_s: float | None = None
        self._watchdog_tripped = False
        self._timeout_events: list[WatchdogTimeout] = []
        self._error_code = int(MotorError.NONE)
        #: Clock time until which the motor has no power (power_cycle); -inf: powered.
        self._unpowered_until_s = -math.inf
        self._loop: _ServeLoop | None = None
        #: Frames addressed to this motor that were handled, and ones dropped as malformed.
        self.frames_handled = 0
        self.malformed_frames = 0

    # -- the patient's side

    def set_joint_state(self, position_rad: float, velocity_rad_s: float) -> None:
        """Joint angle and speed at the output shaft, from the simulated patient."""
        if not (math.isfinite(position_rad) and math.isfinite(velocity_rad_s)):
            raise ValueError(
                f"non-finite joint state ({position_rad!r}, {velocity_rad_s!r}) for motor "
                f"{self._motor_id}"
            )
        with self._lock:
            self._joint_position_rad = position_rad
            self._joint_velocity_rad_s = velocity_rad_s

    @property
    def joint_velocity_rad_s(self) -> float:
        with self._lock:
            return self._joint_velocity_rad_s

    @property
    def joint_position_rad(self) -> float:
        """The joint's true angle (motor frame, before zero offset and encoder sign)."""
        with self._lock:
            return self._joint_position_rad

    def step_load(self, dt_s: float) -> None:
        """Advance the attached :class:`PendulumLoad` by ``dt_s`` under the applied torque.

        The joint then follows the motor (bring-up); :meth:`set_joint_state` hands it
        back to the patient model. No-op without a load.
        """
        if self._load is None:
            return
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        load = self._load
        with self._lock:
            self._check_watchdog_locked(self._clock())
            remaining = dt_s
            while remaining > 1e-12:
                h = min(LOAD_SUBSTEP_S, remaining)
                torque = self._torque_locked()
                accel = (
                    torque
                    - load.damping_nm_s_per_rad * self._joint_velocity_rad_s
                    - load.stiffness_nm_per_rad * (self._joint_position_rad - load.rest_rad)
                ) / load.inertia_kg_m2
                self._joint_velocity_rad_s += accel * h
                self._joint_position_rad += self._joint_velocity_rad_s * h
                remaining -= h

    @property
    def applied_torque_nm(self) -> float:
        """Torque the motor applies now (the watchdog is evaluated on ``clock`` first)."""
        with self._lock:
            self._check_watchdog_locked(self._clock())
            return self._torque_locked()

    # -- fault injection and inspection

    def inject_error(self, error_code: int) -> None:
        """Report ``error_code`` in every reply from now on, with the output off."""
        if not 0 <= error_code <= 0xFF:
            raise ValueError(f"error code {error_code} does not fit in a byte")
        with self._lock:
            self._error_code = int(error_code)

    def clear_error(self) -> None:
        self.inject_error(MotorError.NONE)

    def power_cycle(self, off_s: float, rotor_turns: int = 0) -> None:
        """Cut the motor's power for ``off_s`` and restore it (a hardware E-STOP pressed and
        released, a loose supply connector).

        While unpowered the motor applies no torque and answers no frame. It powers up out
        of motor mode, and its output position reads ``rotor_turns`` whole rotor turns
        (``360 / gear_ratio`` deg each) off from where it read before: the AK80-9 keeps
        count of output turns only while powered, so after power-up the position comes
        from the single-turn rotor encoder through the gear and is ambiguous by whole
        rotor turns (see :mod:`controller.hardware.bus_faults`).
        """
        if not (math.isfinite(off_s) and off_s > 0.0):
            raise ValueError(f"off_s must be finite and > 0, got {off_s!r}")
        with self._lock:
            self._unpowered_until_s = self._clock() + off_s
            self._in_motor_mode = False
            self._command = None
            self._last_command_s = None
            self._watchdog_tripped = False
            turn_rad = 2.0 * math.pi / self._limits.gear_ratio
            self._zero_offset_rad -= self._encoder_sign * rotor_turns * turn_rad

    @property
    def powered(self) -> bool:
        with self._lock:
            return self._clock() >= self._unpowered_until_s

    @property
    def motor_id(self) -> int:
        return self._motor_id

    @property
    def bus(self) -> can.BusABC:
        return self._bus

    @property
    def in_motor_mode(self) -> bool:
        with self._lock:
            return self._in_motor_mode

    @property
    def last_command(self) -> MitCommand | None:
        """The last set-point accepted in motor mode, as decoded (i.e. quantized)."""
        with self._lock:
            return self._command

    @property
    def timeout_events(self) -> list[WatchdogTimeout]:
        """Every watchdog trip so far, oldest first (a copy)."""
        with self._lock:
            return list(self._timeout_events)

    @property
    def temperature_c(self) -> float:
        with self._lock:
            return self._temperature_c

    @temperature_c.setter
    def temperature_c(self, value: float) -> None:
        with self._lock:
            self._temperature_c = value

    # -- stepping

    def handle_frame(self, msg: can.Message) -> bool:
        """Act on ``msg`` if it is addressed to this motor and reply; False if it is not."""
        if (
            msg.is_error_frame
            or msg.is_remote_frame
            or msg.is_extended_id
            or msg.arbitration_id != self._motor_id
        ):
            return False
        if self._servo_mode or not self.powered:
            # Servo mode listens for extended-id frames only: MIT frames go unanswered.
            # Unpowered, nothing answers.
            return True
        data = bytes(msg.data)
        if self._ignores_enter and parse_special(data) is SpecialCommand.ENTER_MOTOR_MODE:
            return True
        with self._lock:
            now_s = self._clock()
            # Account for the silence before this frame before the frame re-arms the timer.
            self._check_watchdog_locked(now_s)
            if msg.dlc != len(data) or len(data) != 8:
                # The firmware drops frames it cannot parse and sends nothing back.
                self.malformed_frames += 1
                logger.warning(
                    "sim motor %d: dropped frame with %d data bytes", self._motor_id, len(data)
                )
                return True
            self._apply_locked(data, now_s)
            self.frames_handled += 1
            reply = encode_reply(self._state_locked(), self._limits)
        self._send(reply)
        return True

    def process_pending(self) -> int:
        """Handle every frame already queued on the bus, then check the watchdog.

        Never blocks. Returns the number of frames that were addressed to this motor.
        For stepped use only: while :meth:`start`'s thread runs, it owns the bus.
        """
        if self._loop is not None:
            raise RuntimeError(f"sim motor {self._motor_id} is served by its thread")
        handled = _serve_pending(self._bus, [self])
        self.check_watchdog()
        return handled

    def check_watchdog(self, now_s: float | None = None) -> bool:
        """Drop the torque if commands stopped; True if it tripped on this call.

        ``now_s`` defaults to ``clock()``.
        """
        with self._lock:
            return self._check_watchdog_locked(self._clock() if now_s is None else now_s)

    # -- background thread

    def start(self, poll_interval_s: float = DEFAULT_POLL_INTERVAL_S) -> None:
        """Serve the bus on a daemon thread until :meth:`stop`."""
        if self._loop is not None:
            raise RuntimeError(f"sim motor {self._motor_id} is already running")
        self._loop = _ServeLoop(self._bus, [self], poll_interval_s)
        self._loop.start()

    def stop(self) -> None:
        """Stop the thread started by :meth:`start` (no-op if it is not running)."""
        if self._loop is not None:
            self._loop.stop()
            self._loop = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    # -- internals (call with the lock held)

    def _apply_locked(self, data: bytes, now_s: float) -> None:
        special = parse_special(data)
        if special is SpecialCommand.ENTER_MOTOR_MODE:
            self._in_motor_mode = True
            self._command = None
            self._last_command_s = now_s
            self._watchdog_tripped = False
        elif special is SpecialCommand.EXIT_MOTOR_MODE:
            self._in_motor_mode = False
            self._command = None
            self._last_command_s = None
            self._watchdog_tripped = False
        elif special is SpecialCommand.SET_ZERO:
            self._zero_offset_rad = self._joint_position_rad
        elif self._in_motor_mode:
            try:
                self._command = decode_command(data, self._limits)
            except FrameError:  # pragma: no cover - length was checked by the caller
                self.malformed_frames += 1
                return
            self._last_command_s = now_s
            self._watchdog_tripped = False
        # Outside motor mode the firmware ignores set-points but still answers.

    def _check_watchdog_locked(self, now_s: float) -> bool:
        if not self._in_motor_mode or self._watchdog_tripped or self._last_command_s is None:
            return False
        silence_s = now_s - self._last_command_s
        if silence_s <= self._watchdog_timeout_s:
            return False
        self._watchdog_tripped = True
        self._timeout_events.append(WatchdogTimeout(time_s=now_s, since_last_command_s=silence_s))
        logger.warning(
            "sim motor %d: no command for %.1f ms, torque set to zero",
            self._motor_id,
            silence_s * 1e3,
        )
        return True

    def _torque_locked(self) -> float:
        command = self._command
        if (
            command is None
            or not self._in_motor_mode
            or self._watchdog_tripped
            or self._error_code != MotorError.NONE
        ):
            return 0.0
        position_rad = self._position_locked()
        torque_nm = (
            command.kp_nm_per_rad * (command.position_rad - position_rad)
            + command.kd_nm_s_per_rad
            * (command.velocity_rad_s - self._encoder_sign * self._joint_velocity_rad_s)
            + command.torque_nm
        )
        limit = self._limits.torque_max_nm
        return min(max(torque_nm, -limit), limit)

    def _position_locked(self) -> float:
        return self._encoder_sign * (self._joint_position_rad - self._zero_offset_rad)

    def _state_locked(self) -> MotorState:
        return MotorState(
            motor_id=self._motor_id,
            position_rad=self._position_locked(),
            velocity_rad_s=self._encoder_sign * self._joint_velocity_rad_s,
            torque_nm=self._torque_locked(),
            temperature_c=self._temperature_c,
            error_code=self._error_code,
        )

    def _send(self, data: bytes) -> None:
        msg = can.Message(arbitration_id=self._reply_id, data=data, is_extended_id=False)
        try:
            self._bus.send(msg, timeout=REPLY_SEND_TIMEOUT_S)
        except can.CanError:
            # A lost reply is what the driver's timeout exists for; keep serving.
            logger.exception("sim motor %d: reply not sent", self._motor_id)


class SimulatedMotorBus:
    """Several simulated motors behind one bus object, each frame read once.

    Use it when the motors share a connection (one socketcand or slcan link); motors on
    separate bus objects can each run on their own.
    """

    def __init__(self, bus: can.BusABC, motors: Sequence[SimulatedAK80]) -> None:
        if any(motor.bus is not bus for motor in motors):
            raise ValueError("every motor must reply on the bus it is served from")
        motor_ids = [motor.motor_id for motor in motors]
        if len(set(motor_ids)) != len(motor_ids):
            raise ValueError(f"duplicate motor ids {motor_ids}")
        self._bus = bus
        self._motors = list(motors)
        self._loop: _ServeLoop | None = None

    @property
    def motors(self) -> list[SimulatedAK80]:
        return list(self._motors)

    def process_pending(self) -> int:
        """Handle every queued frame, then check every motor's watchdog (stepped use)."""
        if self._loop is not None:
            raise RuntimeError("simulated motor bus is served by its thread")
        handled = _serve_pending(self._bus, self._motors)
        for motor in self._motors:
            motor.check_watchdog()
        return handled

    def start(self, poll_interval_s: float = DEFAULT_POLL_INTERVAL_S) -> None:
        if self._loop is not None:
            raise RuntimeError("simulated motor bus is already running")
        self._loop = _ServeLoop(self._bus, self._motors, poll_interval_s)
        self._loop.start()

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.stop()
            self._loop = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()


def _dispatch(msg: can.Message, motors: Sequence[SimulatedAK80]) -> bool:
    return any(motor.handle_frame(msg) for motor in motors)


def _serve_pending(bus: can.BusABC, motors: Sequence[SimulatedAK80]) -> int:
    handled = 0
    while (msg := bus.recv(timeout=0.0)) is not None:
        handled += _dispatch(msg, motors)
    return handled


class _ServeLoop:
    """Receive loop on a daemon thread: dispatch frames, check watchdogs every poll."""

    def __init__(
        self, bus: can.BusABC, motors: Sequence[SimulatedAK80], poll_interval_s: float
    ) -> None:
        if not (math.isfinite(poll_interval_s) and poll_interval_s > 0.0):
            raise ValueError(f"poll_interval_s must be finite and > 0, got {poll_interval_s}")
        self._bus = bus
        self._motors = list(motors)
        self._poll_interval_s = poll_interval_s
        self._stop = threading.Event()
        ids = ",".join(str(motor.motor_id) for motor in self._motors)
        self._thread = threading.Thread(target=self._run, name=f"sim-ak80[{ids}]", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=self._poll_interval_s)
            except can.CanError:
                logger.exception("simulated motor bus failed; receive loop stops")
                return
            if msg is not None:
                _dispatch(msg, self._motors)
            for motor in self._motors:
                motor.check_watchdog()
