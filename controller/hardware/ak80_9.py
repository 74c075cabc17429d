"""CubeMars AK-series motors in MIT mode: the CAN frame codec and a driver for one motor.

:class:`AK80Driver` is the implementation of :class:`controller.hardware.motor.Motor`
for every model of :data:`controller.hardware.motor_models.MOTOR_MODELS` (the AK80-9
this project runs, the AK70-10): the packing and the error codes are the same for all
of them, only the ranges differ, and those come in as :class:`MitLimits`. The exchange
(waiting for replies, timeouts, stale frames) is the port's
(:func:`controller.hardware.motor.collect_replies`); this module writes only the frames.

Where this sits in the data flow: each 100 Hz tick the controller sends one MIT-mode
command per hip motor and reads each motor's reply, which carries the encoder position
and velocity the phase estimator consumes and the torque the motor applied. The same
frames go to the real motors (socketcan on the target computer) and to
:class:`controller.sim.sim_motor.SimulatedAK80`; this module does not know which.

Protocol (the mini-cheetah packing CubeMars adopted for MIT mode; big-endian bit fields):

* **Command**, standard 11-bit id = motor id, 8 bytes::

    [0..1]  position      16 bit   p_des
    [2]     velocity      hi 8 of 12
    [3]     velocity lo 4 | Kp hi 4
    [4]     Kp            lo 8 of 12
    [5]     Kd            hi 8 of 12
    [6]     Kd lo 4       | torque hi 4
    [7]     torque        lo 8 of 12   feed-forward torque

  The motor applies ``t = Kp (p_des - p) + Kd (v_des - v) + t_ff``.

* **Reply**, 8 bytes::

    [0]     motor id
    [1..2]  position      16 bit
    [3]     velocity      hi 8 of 12
    [4]     velocity lo 4 | torque hi 4
    [5]     torque        lo 8 of 12
    [6]     temperature   raw byte, deg C = raw + MitLimits.temperature_offset_c
    [7]     error code    see MotorError

  Sources disagree on the arbitration id of the reply (the host id, 0 by default, in
  the mini-cheetah lineage, or the motor's own id), so the driver accepts both and
  identifies the motor by byte 0.

* **Special frames**: ``FF FF FF FF FF FF FF FC`` enter motor mode, ``... FD`` exit
  motor mode, ``... FE`` set the current position as zero. The motor answers each with a
  reply frame.

Every field is a linear map of ``[min, max]`` onto ``[0, 2**bits - 1]``. The ranges are
not fixed by the protocol: CubeMars manuals and firmware releases publish different
velocity and torque ranges for the same AK80-9, and a wrong range silently scales every
command. They therefore live in :class:`MitLimits`, which config provides, rather than
in constants. The encoder rounds to the nearest level
(the mini-cheetah truncates), so decoding returns the value within half a quantization
step; values outside the range are clamped, and NaN or infinity raise ``ValueError``
because a frame built from NaN would command an arbitrary torque.

Faults (an error code in a reply, no reply within the timeout, a malformed frame, a
failed send) raise :class:`MotorFault`; nothing here only logs a warning and carries on.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from types import TracebackType
from typing import Final, Self

import can

from controller.hardware.motor import (
    MAX_MOTOR_ID,
    FaultKind,
    MotorFault,
    MotorState,
    check_motor_id,
    collect_replies,
    discard_stale_frames,
)
from controller.hardware.motor_models import (
    KD_BITS,
    KP_BITS,
    POSITION_BITS,
    TORQUE_BITS,
    VELOCITY_BITS,
    MitLimits,
)

logger = logging.getLogger(__name__)

FRAME_LENGTH: Final = 8

#: Arbitration id the host uses, and on which mini-cheetah-lineage firmware replies.
DEFAULT_HOST_ID: Final = 0


# --------------------------------------------------------------------------- scalar maps


def float_to_uint(value: float, x_min: float, x_max: float, bits: int) -> int:
    """Map ``value`` linearly onto ``[0, 2**bits - 1]``, clamping to ``[x_min, x_max]``.

    Raises ``ValueError`` for NaN or infinity: clamping would turn them into a range
    endpoint, i.e. a full-scale command nobody asked for.
    """
    if not math.isfinite(value):
        raise ValueError(f"cannot encode non-finite value {value!r}")
    levels = (1 << bits) - 1
    clamped = min(max(value, x_min), x_max)
    # Round half up (not Python's round-half-even) so the map is the same on every level.
    raw = math.floor((clamped - x_min) * levels / (x_max - x_min) + 0.5)
    return min(max(raw, 0), levels)


def uint_to_float(raw: int, x_min: float, x_max: float, bits: int) -> float:
    """Inverse of :func:`float_to_uint` (to within one quantization step)."""
    levels = (1 << bits) - 1
    if not 0 <= raw <= levels:
        raise ValueError(f"raw value {raw} does not fit in {bits} bits")
    return x_min + raw * (x_max - x_min) / levels


# --------------------------------------------------------------------------- frames


class SpecialCommand(enum.Enum):
    """The three fixed MIT-mode frames; each value is the frame's 8 data bytes."""

    ENTER_MOTOR_MODE = b"\xff\xff\xff\xff\xff\xff\xff\xfc"
    EXIT_MOTOR_MODE = b"\xff\xff\xff\xff\xff\xff\xff\xfd"
    SET_ZERO = b"\xff\xff\xff\xff\xff\xff\xff\xfe"

    @property
    def frame(self) -> bytes:
        value: bytes = self.value
        return value


def parse_special(data: bytes | bytearray) -> SpecialCommand | None:
    """The special command these data bytes are, or None for an ordinary frame."""
    try:
        return SpecialCommand(bytes(data))
    except ValueError:
        return None


class MotorError(enum.IntEnum):
    """Error codes of byte 7 of the AK-series reply."""

    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER_FAULT = 5
    MOSFET_OVER_TEMPERATURE = 6
    MOTOR_LOCK_UP = 7


class FrameError(ValueError):
    """Data bytes that are not a valid frame of the expected kind."""


@dataclass(frozen=True)
class MitCommand:
    """One MIT-mode set-point: ``t = kp (position - p) + kd (velocity - v) + torque``."""

    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    kp_nm_per_rad: float = 0.0
    kd_nm_s_per_rad: float = 0.0
    torque_nm: float = 0.0


def encode_command(command: MitCommand, limits: MitLimits) -> bytes:
    """Pack a set-point into the 8 data bytes of an MIT-mode command frame.

    Raises ``ValueError`` for a non-finite field and for the (absurd) set-point whose
    packing coincides with a special frame: position, velocity, Kp and Kd all at their
    maxima and torque in its top three levels would otherwise be read as enter motor
    mode, exit motor mode or set zero.
    """
    p = float_to_uint(
        command.position_rad, -limits.position_max_rad, limits.position_max_rad, POSITION_BITS
    )
    v = float_to_uint(
        command.velocity_rad_s,
        -limits.velocity_max_rad_s,
        limits.velocity_max_rad_s,
        VELOCITY_BITS,
    )
    kp = float_to_uint(command.kp_nm_per_rad, 0.0, limits.kp_max_nm_per_rad, KP_BITS)
    kd = float_to_uint(command.kd_nm_s_per_rad, 0.0, limits.kd_max_nm_s_per_rad, KD_BITS)
    t = float_to_uint(command.torque_nm, -limits.torque_max_nm, limits.torque_max_nm, TORQUE_BITS)
    data = bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )
    if parse_special(data) is not None:
        raise ValueError(f"command {command} packs to a special frame {data.hex(' ')}")
    return data


def decode_command(data: bytes | bytearray, limits: MitLimits) -> MitCommand:
    """Unpack an MIT-mode command frame (what the motor, or its simulation, does)."""
    if len(data) != FRAME_LENGTH:
        raise FrameError(f"command frame has {len(data)} bytes, expected {FRAME_LENGTH}")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(
        position_rad=uint_to_float(
            p, -limits.position_max_rad, limits.position_max_rad, POSITION_BITS
        ),
        velocity_rad_s=uint_to_float(
            v, -limits.velocity_max_rad_s, limits.velocity_max_rad_s, VELOCITY_BITS
        ),
        kp_nm_per_rad=uint_to_float(kp, 0.0, limits.kp_max_nm_per_rad, KP_BITS),
        kd_nm_s_per_rad=uint_to_float(kd, 0.0, limits.kd_max_nm_s_per_rad, KD_BITS),
        torque_nm=uint_to_float(t, -limits.torque_max_nm, limits.torque_max_nm, TORQUE_BITS),
    )


def encode_reply(state: MotorState, limits: MitLimits) -> bytes:
    """Pack a motor state into a reply frame (the motor's side; used by the simulation).

    ``timestamp_s`` is not transmitted. Temperature is rounded to a whole degree and
    clamped to what the byte can carry; the error code must fit in a byte.
    """
    if not 0 <= state.motor_id <= MAX_MOTOR_ID:
        raise ValueError(f"motor id {state.motor_id} does not fit in byte 0")
    if not 0 <= state.error_code <= 0xFF:
        raise ValueError(f"error code {state.error_code} does not fit in a byte")
    if not math.isfinite(state.temperature_c):
        raise ValueError(f"cannot encode non-finite temperature {state.temperature_c!r}")
    p = float_to_uint(
        state.position_rad, -limits.position_max_rad, limits.position_max_rad, POSITION_BITS
    )
    v = float_to_uint(
        state.velocity_rad_s,
        -limits.velocity_max_rad_s,
        limits.velocity_max_rad_s,
        VELOCITY_BITS,
    )
    t = float_to_uint(state.torque_nm, -limits.torque_max_nm, limits.torque_max_nm, TORQUE_BITS)
    temperature_raw = math.floor(state.temperature_c - limits.temperature_offset_c + 0.5)
    temperature_raw = min(max(temperature_raw, 0), 0xFF)
    return bytes(
        (
            state.motor_id,
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (t >> 8),
            t & 0xFF,
            temperature_raw,
            state.error_code,
        )
    )


def decode_reply(
    data: bytes | bytearray, limits: MitLimits, *, timestamp_s: float = 0.0
) -> MotorState:
    """Unpack a reply frame; raises :class:`FrameError` if it is not 8 bytes long."""
    if len(data) != FRAME_LENGTH:
        raise FrameError(f"reply frame has {len(data)} bytes, expected {FRAME_LENGTH}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    return MotorState(
        motor_id=data[0],
        position_rad=uint_to_float(
            p, -limits.position_max_rad, limits.position_max_rad, POSITION_BITS
        ),
        velocity_rad_s=uint_to_float(
            v, -limits.velocity_max_rad_s, limits.velocity_max_rad_s, VELOCITY_BITS
        ),
        torque_nm=uint_to_float(t, -limits.torque_max_nm, limits.torque_max_nm, TORQUE_BITS),
        temperature_c=data[6] + limits.temperature_offset_c,
        error_code=data[7],
        timestamp_s=timestamp_s,
    )


# --------------------------------------------------------------------------- faults


_ERROR_CODE_KINDS: Final[dict[int, FaultKind]] = {
    MotorError.OVER_TEMPERATURE: FaultKind.OVER_TEMPERATURE,
    MotorError.OVER_CURRENT: FaultKind.OVER_CURRENT,
    MotorError.OVER_VOLTAGE: FaultKind.OVER_VOLTAGE,
    MotorError.UNDER_VOLTAGE: FaultKind.UNDER_VOLTAGE,
    MotorError.ENCODER_FAULT: FaultKind.ENCODER_FAULT,
    MotorError.MOSFET_OVER_TEMPERATURE: FaultKind.MOSFET_OVER_TEMPERATURE,
    MotorError.MOTOR_LOCK_UP: FaultKind.MOTOR_LOCK_UP,
}


def fault_kind_for_error_code(error_code: int) -> FaultKind | None:
    """The fault a reply's error code means, or None for code 0 (no error)."""
    if error_code == MotorError.NONE:
        return None
    return _ERROR_CODE_KINDS.get(error_code, FaultKind.UNKNOWN_ERROR)


class AK80Driver:
    """One AK80-9 in MIT mode on a python-can bus that the caller built and owns.

    The driver never creates or shuts down the bus: config decides the interface
    (socketcan on the target, socketcand or virtual in simulation). The bus must not
    echo the driver's own frames back (python-can's default ``receive_own_messages``
    is False), because a command to motor ``n`` has arbitration id ``n``, like a
    reply from firmware that answers on the motor's own id.

    Two ways to talk to the motor:

    * :meth:`command` sends one set-point and waits for that motor's reply. Frames from
      other motors are dropped while waiting, so it suits one motor per bus object.
    * :meth:`send_command` then :meth:`poll_reply` (one motor) or
      :func:`collect_replies` (several motors sharing one bus object): send every
      motor's command first, then read all replies, so a tick costs one bus round trip
      instead of one per motor.

    As a context manager it enters motor mode on entry and, on exit, commands zero
    torque and leaves motor mode, even when the block raised. Not thread-safe: use one
    driver from one thread (the control loop's).
    """

    def __init__(
        self,
        bus: can.BusABC,
        motor_id: int,
        limits: MitLimits | None = None,
        *,
        reply_timeout_s: float = 0.005,
        host_id: int = DEFAULT_HOST_ID,
    ) -> None:
        """``reply_timeout_s``: a command and its reply take a fraction of a millisecond
        on the wire at 1 Mbit/s; the 5 ms default leaves room for a user-space CAN bridge
        (the simulator's) and stays within half of a 10 ms tick. ``host_id``: the
        arbitration id replies may arrive on besides the motor's own."""
        check_motor_id(motor_id)
        if motor_id == host_id:
            raise ValueError(f"motor id {motor_id} equals the host id")
        if not (math.isfinite(reply_timeout_s) and reply_timeout_s > 0.0):
            raise ValueError(f"reply_timeout_s must be finite and > 0, got {reply_timeout_s}")
        self._bus = bus
        self._motor_id = motor_id
        self._limits = limits if limits is not None else MitLimits()
        self._reply_timeout_s = reply_timeout_s
        self._host_id = host_id
        self._in_motor_mode = False
        self._last_state: MotorState | None = None
        #: Frames seen while waiting that were not this motor's (other ids, error frames).
        self.ignored_frames = 0

    # -- properties

    @property
    def bus(self) -> can.BusABC:
        return self._bus

    @property
    def motor_id(self) -> int:
        return self._motor_id

    @property
    def limits(self) -> MitLimits:
        return self._limits

    @property
    def reply_timeout_s(self) -> float:
        return self._reply_timeout_s

    @property
    def in_motor_mode(self) -> bool:
        """True from sending the enter frame until sending the exit frame."""
        return self._in_motor_mode

    @property
    def last_state(self) -> MotorState | None:
        """The most recent reply accepted from this motor."""
        return self._last_state

    # -- mode changes (each waits for the motor's reply)

    def enter_motor_mode(self) -> MotorState:
        """Enable the motor's current loop; it then applies commands."""
        state = self._special_exchange(SpecialCommand.ENTER_MOTOR_MODE)
        logger.info("motor %d entered motor mode", self._motor_id)
        return state

    def exit_motor_mode(self) -> MotorState:
        """Disable the motor's current loop (the joint becomes free)."""
        state = self._special_exchange(SpecialCommand.EXIT_MOTOR_MODE)
        logger.info("motor %d left motor mode", self._motor_id)
        return state

    def set_zero(self) -> MotorState:
        """Make the current position the motor's zero."""
        state = self._special_exchange(SpecialCommand.SET_ZERO)
        logger.info("motor %d zeroed", self._motor_id)
        return state

    def send_enable(self) -> None:
        """Send the enter-motor-mode frame without waiting."""
        self.send_special(SpecialCommand.ENTER_MOTOR_MODE)

    def send_disable(self) -> None:
        """Send the exit-motor-mode frame without waiting."""
        self.send_special(SpecialCommand.EXIT_MOTOR_MODE)

    def send_set_zero(self) -> None:
        """Send the set-zero frame without waiting."""
        self.send_special(SpecialCommand.SET_ZERO)

    def send_special(self, special: SpecialCommand) -> None:
        """Send a special frame without waiting (e.g. enter motor mode on both motors,
        then :func:`collect_replies`)."""
        self._send(special.frame)
        if special is SpecialCommand.ENTER_MOTOR_MODE:
            self._in_motor_mode = True
        elif special is SpecialCommand.EXIT_MOTOR_MODE:
            self._in_motor_mode = False

    # -- commands

    def command(
        self,
        *,
        position_rad: float = 0.0,
        velocity_rad_s: float = 0.0,
        kp_nm_per_rad: float = 0.0,
        kd_nm_s_per_rad: float = 0.0,
        torque_nm: float = 0.0,
    ) -> MotorState:
        """Send one set-point and return the motor's reply to it.

        Keyword-only so a torque can never be passed as a position by argument order.
        All zero (the default) is "no torque".
        """
        discard_stale_frames(self._bus)
        self.send_command(
            position_rad=position_rad,
            velocity_rad_s=velocity_rad_s,
            kp_nm_per_rad=kp_nm_per_rad,
            kd_nm_s_per_rad=kd_nm_s_per_rad,
            torque_nm=torque_nm,
        )
        return self.poll_reply()

    def send_command(
        self,
        *,
        position_rad: float = 0.0,
        velocity_rad_s: float = 0.0,
        kp_nm_per_rad: float = 0.0,
        kd_nm_s_per_rad: float = 0.0,
        torque_nm: float = 0.0,
    ) -> None:
        """Send one set-point without waiting; read the reply with :meth:`poll_reply`
        or :func:`collect_replies`. Raises ``ValueError`` for non-finite values."""
        command = MitCommand(
            position_rad=position_rad,
            velocity_rad_s=velocity_rad_s,
            kp_nm_per_rad=kp_nm_per_rad,
            kd_nm_s_per_rad=kd_nm_s_per_rad,
            torque_nm=torque_nm,
        )
        self._send(encode_command(command, self._limits))

    def poll_reply(self, timeout_s: float | None = None) -> MotorState:
        """Wait up to ``timeout_s`` (default: the reply timeout) for this motor's reply.

        Frames that are not this motor's are skipped (and dropped). Raises
        :class:`MotorFault` on timeout, on a malformed frame and on a non-zero error code.
        """
        return collect_replies([self], timeout_s)[self._motor_id]

    def accept_frame(self, msg: can.Message) -> MotorState | None:
        """Decode ``msg`` if it is this motor's reply; None if it belongs to someone else.

        Raises :class:`MotorFault` for a malformed frame on the reply channel (wrong
        length; this motor's arbitration id with another id in byte 0) and for a reply
        with a non-zero error code.
        """
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            # Error frames are the interface's business (a missing reply will follow);
            # extended ids belong to other protocols (e.g. the AK servo mode).
            self.ignored_frames += 1
            return None
        if msg.arbitration_id not in (self._host_id, self._motor_id):
            self.ignored_frames += 1
            logger.debug("ignoring frame with id 0x%03x", msg.arbitration_id)
            return None
        data = bytes(msg.data)
        if msg.dlc != FRAME_LENGTH or len(data) != FRAME_LENGTH:
            raise MotorFault(
                FaultKind.MALFORMED_FRAME,
                f"frame on id 0x{msg.arbitration_id:03x} has dlc {msg.dlc} and "
                f"{len(data)} data bytes, expected {FRAME_LENGTH}",
                motor_id=self._motor_id,
            )
        if data[0] != self._motor_id:
            if msg.arbitration_id == self._motor_id:
                raise MotorFault(
                    FaultKind.MALFORMED_FRAME,
                    f"frame on id 0x{msg.arbitration_id:03x} names motor {data[0]} in byte 0",
                    motor_id=self._motor_id,
                )
            # Another motor's reply on the shared host id.
            self.ignored_frames += 1
            return None
        state = decode_reply(data, self._limits, timestamp_s=msg.timestamp)
        self._last_state = state
        kind = fault_kind_for_error_code(state.error_code)
        if kind is not None:
            raise MotorFault(
                kind, f"error code {state.error_code}", motor_id=self._motor_id, state=state
            )
        return state

    # -- context manager

    def __enter__(self) -> Self:
        try:
            self.enter_motor_mode()
        except MotorFault:
            # The enter frame may have reached the motor even if its reply did not
            # come back: ask it to leave motor mode before reporting the fault.
            try:
                self.send_special(SpecialCommand.EXIT_MOTOR_MODE)
            except MotorFault:
                logger.exception("motor %d: exit frame after failed entry", self._motor_id)
            self._in_motor_mode = False
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        faults: list[MotorFault] = []
        # Zero torque first so the joint is unloaded even if the exit frame is lost.
        for step in (self.command, self.exit_motor_mode):
            try:
                step()
            except MotorFault as fault:
                faults.append(fault)
                logger.error("motor %d: %s while shutting down", self._motor_id, fault)
        self._in_motor_mode = False
        # Do not mask the exception that ended the block; otherwise report the fault.
        if faults and exc is None:
            raise faults[0]

    # -- internals

    def _special_exchange(self, special: SpecialCommand) -> MotorState:
        discard_stale_frames(self._bus)
        self.send_special(special)
        return self.poll_reply()

    def _send(self, data: bytes) -> None:
        msg = can.Message(arbitration_id=self._motor_id, data=data, is_extended_id=False)
        try:
            # A bounded send: a full transmit queue must not stall the 100 Hz loop.
            self._bus.send(msg, timeout=self._reply_timeout_s)
        except (can.CanError, OSError) as error:
            # OSError: python-can's socketcand client lets a closed connection's
            # BrokenPipeError through; it is a failed send like any other.
            raise MotorFault(
                FaultKind.BUS_ERROR, f"send failed: {error}", motor_id=self._motor_id
            ) from error
