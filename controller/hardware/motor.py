"""The motors behind a port: what a motor does, and the exchange with motors on a bus.

Where this sits in the data flow: the exoskeleton (:class:`controller.hardware.exo.CanExoskeleton`,
the 100 Hz path), bring-up (:mod:`controller.hardware.bringup`) and the motors' position
history (:mod:`controller.hardware.continuity`) talk to the hip motors only through this
module. A :class:`Motor` is one motor's protocol - enable, command, read (decode a reply
frame), disable and the faults a reply reports; :class:`controller.hardware.ak80_9.AK80Driver`
is the one implementation (CubeMars MIT mode, every model of
:data:`controller.hardware.motor_models.MOTOR_MODELS`). What every motor shares is here,
once (python-can's ``BusABC`` idea: the base does the timeouts and the filtering, each
backend writes its frames):

* :func:`collect_replies` - wait, up to a timeout, for one reply from each motor, each
  frame offered to the motors in turn; the timeout, a failed receive and a reply's
  fault are raised as a :class:`MotorFault`;
* :func:`discard_stale_frames` - drop what waits on the bus before an exchange (MIT
  replies carry no sequence number);
* :class:`MotorBus` - the same exchange in the exoskeleton's terms: send one frame to
  each motor, retry, classify error frames
  (:func:`~controller.hardware.bus_faults.classify_error_frame`) and map every motor
  fault onto a named :class:`~controller.hardware.bus_faults.BusFault`, raised as
  :class:`~controller.hardware.bus_faults.BusFaultError`.
"""

from __future__ import annotations

import errno
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final, Protocol

import can

from controller.hardware.bus_faults import (
    BusFault,
    BusFaultError,
    ExoFault,
    bus_lost_reason,
    classify_error_frame,
)

logger = logging.getLogger(__name__)

#: Largest motor id: the reply carries the id in one byte.
MAX_MOTOR_ID: Final = 0xFF
#: Upper bound on frames discarded in one call to :func:`discard_stale_frames`, so a bus
#: flooded by a babbling node cannot hold the control loop forever.
MAX_DISCARDED_FRAMES: Final = 1024


def check_motor_id(motor_id: int) -> None:
    """Raise ``ValueError`` unless ``motor_id`` is a motor's CAN id (1..255)."""
    if not 1 <= motor_id <= MAX_MOTOR_ID:
        raise ValueError(f"motor id must be in 1..{MAX_MOTOR_ID}, got {motor_id}")


# --------------------------------------------------------------------------- vocabulary


@dataclass(frozen=True)
class MotorState:
    """One decoded reply frame."""

    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    temperature_c: float
    error_code: int = 0
    #: Receive time of the frame as python-can stamps it (interface clock, seconds).
    timestamp_s: float = 0.0


class FaultKind(StrEnum):
    """Why a motor exchange failed; compares equal to its string value."""

    OVER_TEMPERATURE = "over_temperature"
    OVER_CURRENT = "over_current"
    OVER_VOLTAGE = "over_voltage"
    UNDER_VOLTAGE = "under_voltage"
    ENCODER_FAULT = "encoder_fault"
    MOSFET_OVER_TEMPERATURE = "mosfet_over_temperature"
    MOTOR_LOCK_UP = "motor_lock_up"
    #: A non-zero error code the motor's table does not know (newer firmware).
    UNKNOWN_ERROR = "unknown_error"
    #: No reply from the motor within the reply timeout.
    TIMEOUT = "timeout"
    #: A frame on the reply channel that is not a valid reply (length, id in byte 0).
    MALFORMED_FRAME = "malformed_frame"
    #: The CAN interface refused to send or receive.
    BUS_ERROR = "bus_error"


class MotorFault(Exception):
    """A motor exchange failed; the control loop must stop applying torque.

    ``kind`` says why, ``motor_id`` which motor's exchange failed, ``state`` the decoded
    reply when there was one (an error-code fault still reports position and
    temperature), ``error_code`` the raw code of an error-code fault.
    """

    def __init__(
        self,
        kind: FaultKind | str,
        detail: str = "",
        *,
        motor_id: int | None = None,
        state: MotorState | None = None,
    ) -> None:
        self.kind = FaultKind(kind)
        self.detail = detail
        self.motor_id = motor_id
        self.state = state
        self.error_code = state.error_code if state is not None else None
        where = f"motor {motor_id}: " if motor_id is not None else ""
        super().__init__(f"{where}{self.kind.value}" + (f": {detail}" if detail else ""))

    def __reduce__(self) -> tuple[Any, ...]:
        # Keep the keyword-only fields when the fault crosses a process boundary (the
        # controller reports faults to the supervisor).
        return (_rebuild_fault, (self.kind.value, self.detail, self.motor_id, self.state))


def _rebuild_fault(
    kind: str, detail: str, motor_id: int | None, state: MotorState | None
) -> MotorFault:
    return MotorFault(kind, detail, motor_id=motor_id, state=state)


class Motor(Protocol):
    """One motor on a python-can bus that the caller owns.

    The ``send_*`` methods send one frame without waiting and raise :class:`MotorFault`
    (``bus_error``) when the interface refuses it; :meth:`accept_frame` reads: it
    decodes a received frame that is this motor's reply, returns None for anything else,
    and raises :class:`MotorFault` for a malformed reply or one with an error code.
    """

    @property
    def bus(self) -> can.BusABC: ...

    @property
    def motor_id(self) -> int: ...

    @property
    def reply_timeout_s(self) -> float: ...

    def send_enable(self) -> None: ...

    def send_disable(self) -> None: ...

    def send_set_zero(self) -> None: ...

    def send_command(
        self,
        *,
        position_rad: float = 0.0,
        velocity_rad_s: float = 0.0,
        kp_nm_per_rad: float = 0.0,
        kd_nm_s_per_rad: float = 0.0,
        torque_nm: float = 0.0,
    ) -> None: ...

    def accept_frame(self, msg: can.Message) -> MotorState | None: ...


# --------------------------------------------------------------------------- the exchange

#: Called with each error frame an exchange sees; it may raise to end the exchange.
ErrorFrameHook = Callable[[can.Message], None]
#: Called with (index of the motor, its reply) for every reply an exchange accepts.
ReplyHook = Callable[[int, MotorState], None]


def recv(bus: can.BusABC, timeout_s: float) -> can.Message | None:
    """One frame from ``bus`` within ``timeout_s``; a refusal is a ``bus_error`` fault.

    ``OSError`` too: python-can's socketcand client lets a closed connection's error
    through; it is a failed receive like any other.
    """
    try:
        return bus.recv(timeout=timeout_s)
    except (can.CanError, OSError) as error:
        raise MotorFault(FaultKind.BUS_ERROR, f"receive failed: {error}") from error


def discard_stale_frames(
    bus: can.BusABC,
    max_frames: int = MAX_DISCARDED_FRAMES,
    *,
    on_error_frame: ErrorFrameHook | None = None,
) -> int:
    """Drop frames already waiting on ``bus``; returns how many were dropped.

    MIT replies carry no sequence number, so a reply that arrived after its exchange
    timed out would be taken for the answer to the next command. Error frames among
    them go to ``on_error_frame`` first.
    """
    dropped = 0
    while dropped < max_frames:
        msg = recv(bus, 0.0)
        if msg is None:
            break
        dropped += 1
        if msg.is_error_frame and on_error_frame is not None:
            on_error_frame(msg)
    if dropped:
        logger.debug("discarded %d stale frame(s)", dropped)
    return dropped


def collect_replies(
    motors: Sequence[Motor],
    timeout_s: float | None = None,
    *,
    on_error_frame: ErrorFrameHook | None = None,
    on_reply: ReplyHook | None = None,
    error_codes_are_faults: bool = True,
) -> dict[int, MotorState]:
    """Read one reply per motor from the bus they share; returns them by motor id.

    Each frame is offered to the motors in turn (the first that accepts it keeps it), so
    one motor's reply is never dropped while waiting for another's; a later reply
    replaces an earlier one. The timeout (default: the largest of the motors' reply
    timeouts) bounds the whole collection. Raises :class:`MotorFault` on the first fault
    (for a timeout, naming the first motor that did not answer). With
    ``error_codes_are_faults`` False, a reply with an error code is a reply like any
    other (bring-up reports the code itself).
    """
    if not motors:
        return {}
    bus = motors[0].bus
    if any(motor.bus is not bus for motor in motors):
        raise ValueError("collect_replies needs motors that share one bus object")
    motor_ids = [motor.motor_id for motor in motors]
    if len(set(motor_ids)) != len(motor_ids):
        raise ValueError(f"duplicate motor ids {motor_ids}")
    timeout = max(m.reply_timeout_s for m in motors) if timeout_s is None else timeout_s
    deadline = time.monotonic() + timeout
    states: dict[int, MotorState] = {}
    while len(states) < len(motors):
        remaining = deadline - time.monotonic()
        msg = recv(bus, remaining) if remaining > 0.0 else None
        if msg is None:
            missing = [motor_id for motor_id in motor_ids if motor_id not in states]
            raise MotorFault(
                FaultKind.TIMEOUT,
                f"no reply within {timeout * 1e3:.1f} ms from motor(s) {missing}",
                motor_id=missing[0],
            )
        if msg.is_error_frame and on_error_frame is not None:
            on_error_frame(msg)
            continue
        for index, motor in enumerate(motors):
            try:
                state = motor.accept_frame(msg)
            except MotorFault as fault:
                if error_codes_are_faults or fault.state is None:
                    raise
                state = fault.state
            if state is not None:
                states[motor.motor_id] = state
                if on_reply is not None:
                    on_reply(index, state)
                break
    return states


# --------------------------------------------------------------------------- the port


class MotorBus:
    """The hip motors on one bus, in the exoskeleton's terms (named faults, sides).

    Every exchange of the exoskeleton and of bring-up goes through :meth:`exchange`;
    every motor fault becomes an :class:`ExoFault` through :meth:`send_fault`,
    :meth:`reply_fault` or :meth:`receive_fault`, so a fault has one name wherever it is
    seen. ``wait_s``: how long one try of an exchange waits for the replies.
    """

    def __init__(
        self, bus: can.BusABC, motors: Sequence[Motor], sides: Sequence[str], *, wait_s: float
    ) -> None:
        if len(motors) != len(sides):
            raise ValueError(f"{len(motors)} motors but {len(sides)} sides")
        if not (math.isfinite(wait_s) and wait_s > 0.0):
            raise ValueError(f"wait_s must be finite and > 0, got {wait_s}")
        self.bus = bus
        self.motors = list(motors)
        self.sides = tuple(sides)
        self.wait_s = wait_s
        #: Why the bus is gone (see BusFault.BUS_LOST); None while it is there.
        self.bus_lost: str | None = None
        #: Error frames seen (all classes, harmless ones too).
        self.error_frames = 0
        #: Error-frame faults seen by exchanges that did not end them, as reported.
        self.bus_errors: list[str] = []

    # -- faults, named once

    def error_frame(self, msg: can.Message) -> ExoFault | None:
        """Count an error frame; the fault it means, or None for a harmless one."""
        self.error_frames += 1
        return classify_error_frame(msg)

    def lose(self, reason: str) -> ExoFault:
        """The bus is gone: remember why; the ``bus_lost`` fault to report."""
        self.bus_lost = reason
        return ExoFault(BusFault.BUS_LOST, lost_detail(reason))

    def send_fault(self, index: int, what: str, fault: MotorFault) -> ExoFault:
        """A send that failed: ``bus_lost`` if the bus is gone, else ``send_failed``."""
        lost = bus_lost_reason(fault)
        if lost is not None:
            return self.lose(lost)
        side = self.sides[index]
        return ExoFault(BusFault.SEND_FAILED, send_hint(side, what, fault), side)

    def reply_fault(self, index: int, fault: MotorFault) -> ExoFault:
        """A motor's reply that is malformed or reports an error code."""
        name = BusFault.MALFORMED_FRAME if fault.kind == "malformed_frame" else BusFault.MOTOR_ERROR
        side = self.sides[index]
        return ExoFault(name, f"{side} motor: {fault.kind}: {fault}", side)

    def receive_fault(self, error: BaseException) -> ExoFault:
        """A receive that failed: ``bus_lost`` if the bus is gone, else ``receive_failed``."""
        lost = bus_lost_reason(error)
        if lost is not None:
            return self.lose(lost)
        detail = error.detail if isinstance(error, MotorFault) else f"receive failed: {error}"
        return ExoFault(BusFault.RECEIVE_FAILED, detail)

    # -- sending and draining

    def send(self, index: int, what: str, send: Callable[[Motor], None]) -> None:
        """Send one frame to motor ``index``; raises :class:`BusFaultError`."""
        try:
            send(self.motors[index])
        except MotorFault as fault:
            raise _error(self.send_fault(index, what, fault)) from fault

    def drain(self, fatal: frozenset[BusFault] | None = None) -> None:
        """Drop what waits on the bus; error frames among it as in :meth:`exchange`."""
        try:
            discard_stale_frames(self.bus, on_error_frame=self._error_frames(fatal))
        except MotorFault as fault:
            raise _error(self.receive_fault(fault)) from fault

    def drain_quietly(self, max_frames: int = 4096) -> None:
        """Drop what waits on the bus; nothing it holds or raises matters."""
        try:
            discard_stale_frames(self.bus, max_frames)
        except MotorFault:
            return

    # -- the exchange

    def exchange(
        self,
        send: Callable[[Motor], None],
        what: str,
        *,
        only: Sequence[int] | None = None,
        missing: BusFault = BusFault.MOTOR_SILENT,
        tries: int = 1,
        discard: bool = False,
        fatal: frozenset[BusFault] | None = None,
        error_codes_are_faults: bool = True,
        before_send: Callable[[int], None] | None = None,
        on_reply: ReplyHook | None = None,
    ) -> list[MotorState]:
        """Send one frame to each motor (``only``: these indices), wait for every reply.

        Up to ``tries`` tries of :attr:`wait_s` each (``discard``: stale frames dropped
        before each); no reply in any is a ``missing`` fault naming the silent motor.
        An error frame whose fault is in ``fatal`` (None: any fault) ends the exchange;
        other faults go to :attr:`bus_errors`. A reply's error code is a
        ``motor_error`` fault unless ``error_codes_are_faults`` is False (the state is
        then the reply). ``on_reply`` gets (index, state) for each reply. Returns the
        replies in the order of ``only``. Raises :class:`BusFaultError`.
        """
        indices = list(range(len(self.motors))) if only is None else list(only)
        motors = [self.motors[i] for i in indices]
        silent = indices[0]
        for _ in range(tries):
            if discard:
                self.drain(fatal)
            for i in indices:
                if before_send is not None:
                    before_send(i)
                self.send(i, what, send)
            try:
                states = collect_replies(
                    motors,
                    self.wait_s,
                    on_error_frame=self._error_frames(fatal),
                    on_reply=None if on_reply is None else lambda k, s: on_reply(indices[k], s),
                    error_codes_are_faults=error_codes_are_faults,
                )
            except MotorFault as fault:
                if fault.kind is FaultKind.TIMEOUT:
                    silent = next(i for i in indices if self.motors[i].motor_id == fault.motor_id)
                    continue
                if fault.kind is FaultKind.BUS_ERROR:
                    raise _error(self.receive_fault(fault)) from fault
                index = next(i for i in indices if self.motors[i].motor_id == fault.motor_id)
                raise _error(self.reply_fault(index, fault)) from fault
            return [states[motor.motor_id] for motor in motors]
        raise BusFaultError(
            missing, self._silence(silent, what, missing, tries), self.sides[silent]
        )

    def _silence(self, index: int, what: str, missing: BusFault, tries: int) -> str:
        motor_id = self.motors[index].motor_id
        hint = (
            "powered but silent: a motor in servo mode or on another CAN id "
            f"(expected id {motor_id}), or no motor power"
            if missing is BusFault.MOTOR_SILENT
            else "it answers frames but did not confirm motor mode"
        )
        each = f" ({tries} tries)" if tries > 1 else ""
        return (
            f"{self.sides[index]} motor (id {motor_id}) did not answer the {what} within "
            f"{self.wait_s * 1e3:.0f} ms{each}: {hint}"
        )

    def _error_frames(self, fatal: frozenset[BusFault] | None) -> ErrorFrameHook:
        def hook(msg: can.Message) -> None:
            bad = self.error_frame(msg)
            if bad is None:
                return
            if fatal is None or bad.fault in fatal:
                raise _error(bad)
            self.bus_errors.append(str(bad))

        return hook


def _error(fault: ExoFault) -> BusFaultError:
    return BusFaultError(fault.fault, fault.detail, fault.side)


def lost_detail(reason: str) -> str:
    """The detail of a ``bus_lost`` fault."""
    return (
        f"the CAN bus is gone ({reason}): the socketcand connection closed, the adapter "
        "was unplugged or the device process ended; torque zero, nothing more is sent"
    )


def send_hint(side: str, what: str, fault: MotorFault) -> str:
    """The detail of a ``send_failed`` fault; names ENOBUFS (nothing acknowledges)."""
    cause = fault.__cause__
    hint = ""
    if isinstance(cause, can.CanOperationError) and (
        getattr(cause, "error_code", None) == errno.ENOBUFS or "No buffer space" in str(cause)
    ):
        hint = " (ENOBUFS: nothing acknowledges - motor power off, e.g. a hardware e-stop)"
    return f"{side} {what} not sent: {fault}{hint}"
