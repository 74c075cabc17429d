"""The exoskeleton as the loop sees it: two hip motors and the foot sensors on one CAN bus.

:class:`CanExoskeleton` implements :class:`controller.core.messages.Exoskeleton` on a python-can
bus it is given (socketcand to the simulated device, socketcan ``can0`` on a Jetson;
:meth:`CanExoskeleton.from_config` builds it from ``[motors]`` and ``[heel_strikes]``).
Each tick the loop calls :meth:`read` - which drains every frame waiting on the bus
without blocking: the motors' replies to the previous tick's commands, error frames, the
foot sensors' frames and, in simulation, the simulator's true phase - and then
:meth:`send`, which sends both torque commands in MIT mode (kp = kd = 0: pure torque)
without waiting. The motors are :class:`~controller.hardware.motor.Motor` objects of the
configured model (``[motors] model``), and every exchange with them goes through the
port (:class:`~controller.hardware.motor.MotorBus`), which names their faults.

Faults are named (:class:`~controller.hardware.bus_faults.BusFault`) and reported in the
reading as ``"<fault>: <detail>"``, which the loop turns into zero torque: a motor error
code, a malformed reply, an error frame (bus-off, controller warning/passive, no ACK), a
failed send (ENOBUFS when nothing acknowledges), a bus that is gone (``bus_lost``: the
socketcand connection closed, the adapter unplugged; nothing is sent on it after), and
- once :meth:`enter` has enabled
the motors - a motor silent for longer than ``silent_after_s``. A reply that does not
come is also seen as a growing ``age_s``; a tick on which the bus is flooded (more than
``max_frames_per_tick`` frames waiting) counts as stale, so a sustained flood ends in a
fault and zero torque. Every fault seen is kept in :attr:`CanExoskeleton.fault_log`.

**Enabling** (:meth:`enter`), because a reply does not prove motor mode (the firmware
answers every frame in any mode) and a powered motor in servo mode or on another id is
silent:

1. a zero command (kp = kd = torque = 0) to each motor *before* motor mode, so the
   motor holds a zero set-point when its current loop switches on (no kick). No reply
   -> ``motor_silent``. Where the motors' position history cannot vouch for the
   position (:mod:`controller.hardware.continuity`: a power cycle, a new connection,
   the visit's first enable), the reply's position is checked against the standing
   zero: more than ``standing_tolerance_deg`` (half a rotor turn) away ->
   ``position_offset`` until the encoders are re-zeroed
   (:func:`controller.hardware.bringup.zero_encoders`). A whole history needs no
   posture: the patient may be walking;
2. the enter-motor-mode frame; it must be answered -> else ``motor_not_enabled``;
3. zero-torque commands until each motor has answered :data:`CONFIRM_REPLIES` of them
   within ``reply_timeout_s`` and reports ~zero torque -> else ``motor_not_enabled``.

Any failure sends the exit-motor-mode frame to both motors and raises
:class:`~controller.hardware.bus_faults.BusFaultError`, so no torque is ever commanded.

**E-STOP**: :meth:`estop` (safe to call from any thread) latches zero: every later
:meth:`send` sends zero whatever it is asked. :meth:`clear` drops every queued frame
(transmit buffer, stale replies, pending faults), forgets the last readings, sends zero
to both motors and releases the latch; nothing sent before is ever sent again (the
driver keeps no command queue), so the next command is whatever the caller then asks
for, from zero. The latch survives :meth:`enter`: a trial enabled while an E-STOP is
latched only ever sends zero.

Motor positions are on the output shaft; hip flexion is positive for both sides
(``direction`` flips a motor mounted the other way). This module imports nothing of the
simulator.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Hashable

import can

from controller.core.config import Config
from controller.core.messages import Reading
from controller.core.tables import HeelStrikeSource
from controller.hardware.bus_faults import BusFault, BusFaultError, ExoFault
from controller.hardware.continuity import PositionContinuity
from controller.hardware.motor import Motor, MotorBus, MotorFault, MotorState
from controller.hardware.motor_models import MitLimits
from controller.hardware.sensors import (
    FootswitchFrame,
    HasSensorIds,
    HeelStrikeFrame,
    SensorIds,
    TruthFrame,
    as_sensor_ids,
    parse_sensor_frame,
)
from controller.hardware.wiring import ENABLE_WAIT_S, ExoWiring, limits_from_config, make_motors

__all__ = ["CanExoskeleton", "ExoWiring", "limits_from_config"]

SIDES = ("left", "right")
#: In-time replies to zero-torque commands each motor must give to confirm motor mode.
CONFIRM_REPLIES = 3
#: Zero-torque exchanges tried before motor mode counts as not confirmed.
CONFIRM_ATTEMPTS = 20
#: Tries of the first zero command before a motor counts as silent.
SILENT_TRIES = 3


class CanExoskeleton:
    def __init__(
        self,
        bus: can.BusABC,
        wiring: ExoWiring | None = None,
        sensors: SensorIds | HasSensorIds | None = None,
        clock: Callable[[], float] = time.monotonic,
        max_frames_per_tick: int = 64,
        *,
        limits: MitLimits | None = None,
        reply_timeout_s: float = 0.005,
        standing_tolerance_deg: float | None = None,
        silent_after_s: float = 0.5,
        continuity: PositionContinuity | None = None,
    ) -> None:
        """``standing_tolerance_deg``: check the position at :meth:`enter` (patient
        standing); None skips the check (the simulated trial device starts mid-walk).
        ``silent_after_s``: after :meth:`enter`, a motor silent this long is a
        ``motor_silent`` fault (its own watchdog has cut torque after 50 ms; the loop
        holds and fades a shorter gap). 0.5 s is the input guard's fault horizon, so a
        host stall of a few hundred ms - which small computers show - is not taken for a
        dead motor. ``continuity``: the motors' position history across trials
        (:mod:`controller.hardware.continuity`); the standing check is then made only
        when that history is broken or this is the visit's first enable. None: check at
        every enable."""
        self.bus = bus
        self.wiring = wiring = wiring if wiring is not None else ExoWiring()
        self.sensors = as_sensor_ids(sensors) if sensors is not None else None
        self.clock = clock
        self.max_frames = max_frames_per_tick
        self.limits = limits if limits is not None else MitLimits()
        self.reply_timeout_s = reply_timeout_s
        self.standing_tolerance_deg = standing_tolerance_deg
        #: The visit's standing readings (deg per side): the enable check compares the
        #: power-up position with these, not with the motors' own zero.
        self.standing_zero_deg = (0.0, 0.0)
        #: Which visit the trial belongs to: the standing check is made at a visit's
        #: first enable (and after a new zero) even when the history is whole.
        self.visit: Hashable = None
        self.continuity = continuity
        #: Why the last enable checked the posture (None: it did not need to).
        self.posture_checked: str | None = None
        self.silent_after_s = silent_after_s
        self.drivers: list[Motor] = make_motors(
            bus,
            (wiring.left_motor_id, wiring.right_motor_id),
            self.limits,
            reply_timeout_s=reply_timeout_s,
        )
        #: The exchange with the motors and the names of its faults (bus_lost, error frames).
        self.port = MotorBus(bus, self.drivers, SIDES, wait_s=max(ENABLE_WAIT_S, reply_timeout_s))
        self._hip = [math.nan, math.nan]
        self._applied = [math.nan, math.nan]
        self._seen_at = [-math.inf, -math.inf]
        self._truth: tuple[float, float] | None = None
        self._pending: list[ExoFault] = []
        self._silent_reported = [False, False]
        self._enabled = False
        self._reply_time = [math.nan, math.nan]
        self._estop = threading.Event()
        #: Every fault seen, oldest first (for the trial's summary).
        self.fault_log: list[ExoFault] = []
        #: The last state each motor reported (hw check, zeroing), by side.
        self.last_state: list[MotorState | None] = [None, None]
        #: Frames nobody expects on this bus (no motor's reply, no configured sensor), by
        #: CAN id: what the trial's summary names.
        self.unknown_ids: dict[int, int] = {}
        self.bursts = 0
        self.contact = [False, False]

    @classmethod
    def from_config(
        cls,
        bus: can.BusABC,
        cfg: Config,
        *,
        truth_id: int | None = None,
        check_standing: bool = True,
        clock: Callable[[], float] = time.monotonic,
        continuity: PositionContinuity | None = None,
    ) -> CanExoskeleton:
        """The exoskeleton ``cfg`` describes on ``bus``. ``truth_id``: the simulator's
        truth channel (never on a real bus). ``check_standing``: check the power-up
        position at :meth:`enter` when ``continuity`` cannot vouch for it."""
        return cls(
            bus,
            ExoWiring.from_config(cfg.motors),
            SensorIds.from_config(cfg.heel_strikes, truth_id=truth_id),
            clock,
            limits=limits_from_config(cfg.motors),
            reply_timeout_s=cfg.motors.reply_timeout_s,
            standing_tolerance_deg=cfg.motors.standing_tolerance_deg if check_standing else None,
            continuity=continuity,
        )

    @property
    def enabled(self) -> bool:
        """True between a successful :meth:`enter` and :meth:`exit`."""
        return self._enabled

    @property
    def bus_lost(self) -> str | None:
        """Why the bus is gone (see BusFault.BUS_LOST); None while it is there."""
        return self.port.bus_lost

    @property
    def error_frames(self) -> int:
        """Error frames seen on the bus so far (harmless ones too)."""
        return self.port.error_frames

    @property
    def faults(self) -> list[str]:
        """The names of every fault seen so far (``BusFault`` values), in order."""
        return [str(f.fault) for f in self.fault_log]

    # -- enabling --------------------------------------------------------------------

    def enter(self) -> None:
        """Enable both motors (zero first, confirm motor mode); raises BusFaultError."""
        self._enabled = False
        self._drain()
        try:
            states = self._zero_first()
            self._check_standing(states)
            self._exchange(
                lambda m: m.send_enable(), BusFault.MOTOR_NOT_ENABLED, "enter motor mode"
            )
            confirmed = self._confirm_motor_mode()
        except BusFaultError as error:
            self._record(error.exo_fault)
            self._leave_motor_mode()
            raise
        self._enabled = True
        now = self.clock()
        self._seen_at = [now, now]
        self._silent_reported = [False, False]
        # The first tick reads before its first command is answered: the replies that
        # confirmed motor mode a moment ago are its readings, not "no reading yet".
        for s, state in enumerate(confirmed):
            sign = self.wiring.direction[s]
            self._hip[s] = math.degrees(state.position_rad) * sign
            self._applied[s] = state.torque_nm * sign

    def _zero_first(self) -> list[MotorState]:
        return self._exchange(
            lambda m: m.send_command(torque_nm=0.0),
            BusFault.MOTOR_SILENT,
            "zero command",
            tries=SILENT_TRIES,
        )

    def _check_standing(self, states: list[MotorState]) -> None:
        tol = self.standing_tolerance_deg
        self.posture_checked = None
        if tol is None:
            return
        visit = (self.visit, self.standing_zero_deg)
        history = self.continuity
        why = "no position history" if history is None else history.unknown_for(visit)
        if why is None:
            return  # followed without a break since the last check: any posture will do
        self.posture_checked = why
        for s, state in enumerate(states):
            hip = math.degrees(state.position_rad) * self.wiring.direction[s]
            hip -= self.standing_zero_deg[s]
            if abs(hip) > tol:
                raise BusFaultError(
                    BusFault.POSITION_OFFSET,
                    f"{SIDES[s]} hip reads {hip:+.1f} deg, more than {tol:.0f} deg (half a "
                    f"rotor turn) from the standing zero, and the motors' position was not "
                    f"followed since the last check ({why}): the output may be off by a "
                    "rotor turn after a power-up; with the patient standing, zero the "
                    "encoders (bringup.zero_encoders) and start again",
                    SIDES[s],
                )
        if self.continuity is not None:
            self.continuity.establish(visit)

    def _confirm_motor_mode(self) -> list[MotorState]:
        """Zero-torque exchanges until both motors confirm; the last replies."""
        in_time = [0, 0]
        for _ in range(CONFIRM_ATTEMPTS):
            sent_at = time.monotonic()
            states = self._exchange(
                lambda m: m.send_command(torque_nm=0.0),
                BusFault.MOTOR_NOT_ENABLED,
                "zero-torque command in motor mode",
                record_times=True,
            )
            for s, state in enumerate(states):
                late = self._reply_time[s] - sent_at > self.reply_timeout_s
                if abs(state.torque_nm) > 2 * self.limits.torque_step_nm:
                    raise BusFaultError(
                        BusFault.MOTOR_NOT_ENABLED,
                        f"{SIDES[s]} motor reports {state.torque_nm:+.2f} N·m for a zero-torque "
                        "command",
                        SIDES[s],
                    )
                if not late:
                    in_time[s] += 1
            if min(in_time) >= CONFIRM_REPLIES:
                return states
        worst = SIDES[in_time.index(min(in_time))]
        raise BusFaultError(
            BusFault.MOTOR_NOT_ENABLED,
            f"{worst} motor answered only {min(in_time)} of {CONFIRM_ATTEMPTS} zero-torque "
            f"commands within {self.reply_timeout_s * 1e3:.1f} ms after entering motor mode",
            worst,
        )

    def _exchange(
        self,
        send: Callable[[Motor], None],
        missing: BusFault,
        what: str,
        *,
        tries: int = 1,
        record_times: bool = False,
    ) -> list[MotorState]:
        """Send one frame to each motor, wait for both replies (ENABLE_WAIT_S a try)."""
        self._reply_time = [math.nan, math.nan]
        continuity = self.continuity

        def on_reply(s: int, state: MotorState) -> None:
            self.last_state[s] = state
            if continuity is not None:
                continuity.observe(s, state)
            if record_times:
                self._reply_time[s] = time.monotonic()

        return self.port.exchange(
            send,
            what,
            missing=missing,
            tries=tries,
            before_send=None if continuity is None else continuity.asked,
            on_reply=on_reply,
        )

    def _leave_motor_mode(self) -> None:
        for motor in self.drivers:
            try:
                motor.send_command(torque_nm=0.0)
                motor.send_disable()
            except MotorFault:
                pass  # the motor's own watchdog zeroes torque
        self._enabled = False

    def exit(self) -> None:
        """Zero torque and leave motor mode on both motors (best effort)."""
        self._leave_motor_mode()

    # -- e-stop ----------------------------------------------------------------------

    def estop(self) -> None:
        """Latch zero torque: every :meth:`send` sends zero until :meth:`clear`.
        Only sets a flag, so any thread may call it; the loop's next send applies it."""
        self._estop.set()

    @property
    def estopped(self) -> bool:
        return self._estop.is_set()

    def clear(self) -> None:
        """After an E-STOP: drop everything queued, start again from zero torque.

        Flushes the interface's transmit buffer, discards stale received frames and
        pending faults, forgets the last readings (old replies never look fresh), sends
        zero to both motors and releases the E-STOP latch. Call from the loop's thread.
        """
        # Not every interface has a transmit buffer to flush.
        with contextlib.suppress(can.CanError, NotImplementedError):
            self.bus.flush_tx_buffer()
        self._drain()
        self._pending.clear()
        self._hip = [math.nan, math.nan]
        self._applied = [math.nan, math.nan]
        self._seen_at = [-math.inf, -math.inf] if not self._enabled else [self.clock()] * 2
        self._silent_reported = [False, False]
        self._send_zero()
        self._estop.clear()

    def _drain(self) -> None:
        self.port.drain_quietly()

    # -- the loop's interface ----------------------------------------------------------

    def read(self) -> Reading:
        strikes = [False, False]
        faults: list[str] = []
        for fault in self._pending:
            faults.append(str(fault))
        self._pending.clear()
        now = self.clock()
        flooded = False
        for n in range(self.max_frames + 1):
            if n == self.max_frames:
                # A flood: leave the rest for the next tick, and do not trust this tick's
                # replies to be current (they may have waited behind the junk).
                self.bursts += 1
                flooded = True
                break
            if self.bus_lost is not None:
                break
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as error:
                faults.append(self._receive_failed(error))
                break
            if msg is None:
                break
            if msg.is_error_frame:
                bad = self.port.error_frame(msg)
                if bad is not None:
                    faults.append(self._record(bad))
                continue
            if self._motor_frame(msg, now, faults):
                continue
            if self.sensors is not None and self._sensor_frame(msg, strikes, faults):
                continue
            self.unknown_ids[msg.arbitration_id] = self.unknown_ids.get(msg.arbitration_id, 0) + 1
        if self._enabled:
            for s in range(2):
                silent_s = now - self._seen_at[s]
                if silent_s > self.silent_after_s and not self._silent_reported[s]:
                    self._silent_reported[s] = True
                    faults.append(
                        self._record(
                            ExoFault(
                                BusFault.MOTOR_SILENT,
                                f"{SIDES[s]} motor (id {self.drivers[s].motor_id}) has not "
                                f"answered for {silent_s * 1e3:.0f} ms",
                                SIDES[s],
                            )
                        )
                    )
        age = (math.inf, math.inf) if flooded else (now - self._seen_at[0], now - self._seen_at[1])
        return Reading(
            hip_deg=(self._hip[0], self._hip[1]),
            age_s=age,
            heel_strikes=(strikes[0], strikes[1]),
            truth_phase_pct=self._truth,
            applied_torque_nm=(self._applied[0], self._applied[1]),
            faults=faults,
        )

    @property
    def unknown_frames(self) -> int:
        """How many frames nobody expects were seen (all ids together)."""
        return sum(self.unknown_ids.values())

    def unknown_frames_by_id(self) -> dict[str, int]:
        """The unexpected frames by CAN id (``"0x123"``), most frequent first."""
        ranked = sorted(self.unknown_ids.items(), key=lambda item: (-item[1], item[0]))
        return {f"0x{can_id:03x}": n for can_id, n in ranked}

    def _record(self, fault: ExoFault) -> str:
        self.fault_log.append(fault)
        return str(fault)

    def _receive_failed(self, error: BaseException) -> str:
        fault = self._lost_once(lambda: self.port.receive_fault(error))
        return str(fault)

    def _lost_once(self, name: Callable[[], ExoFault]) -> ExoFault:
        """The fault ``name`` gives, logged; a ``bus_lost`` one only the first time (the
        bus is gone: nothing is sent on it any more)."""
        first = self.bus_lost is None
        fault = name()
        if fault.fault is not BusFault.BUS_LOST or first:
            self.fault_log.append(fault)
        return fault

    def _sensor_frame(self, msg: can.Message, strikes: list[bool], faults: list[str]) -> bool:
        assert self.sensors is not None
        try:
            frame = parse_sensor_frame(msg, self.sensors)
        except ValueError as exc:
            faults.append(
                self._record(
                    ExoFault(BusFault.MALFORMED_SENSOR_FRAME, f"malformed sensor frame: {exc}")
                )
            )
            return True
        if frame is None:
            return False
        source = self.sensors.source
        if isinstance(frame, HeelStrikeFrame):
            if source is HeelStrikeSource.FORCE_PLATE:
                strikes[SIDES.index(frame.side)] = True
        elif isinstance(frame, FootswitchFrame):
            s = SIDES.index(frame.side)
            if frame.contact and not self.contact[s] and source is HeelStrikeSource.FOOTSWITCH:
                strikes[s] = True
            self.contact[s] = frame.contact
        elif isinstance(frame, TruthFrame):
            self._truth = (
                math.nan if frame.left_phase_pct is None else frame.left_phase_pct,
                math.nan if frame.right_phase_pct is None else frame.right_phase_pct,
            )
        return True

    def _motor_frame(self, msg: can.Message, now: float, faults: list[str]) -> bool:
        for s, driver in enumerate(self.drivers):
            try:
                state = driver.accept_frame(msg)
            except MotorFault as exc:
                faults.append(self._record(self.port.reply_fault(s, exc)))
                return True
            if state is not None:
                sign = self.wiring.direction[s]
                self._hip[s] = math.degrees(state.position_rad) * sign
                self._applied[s] = state.torque_nm * sign
                self._seen_at[s] = now
                self._silent_reported[s] = False
                self.last_state[s] = state
                if self.continuity is not None:
                    self.continuity.observe(s, state)
                return True
        return False

    def send(self, torque_nm: tuple[float, float]) -> None:
        """Send both torque commands (hip frame) without waiting; never raises.

        After :meth:`estop`, zero is sent whatever is asked. A failed send becomes a
        ``send_failed`` fault in the next reading.
        """
        if self._estop.is_set():
            torque_nm = (0.0, 0.0)
        for s, driver in enumerate(self.drivers):
            if self.bus_lost is not None:
                return  # nothing arrives any more; the fault was reported once
            if self.continuity is not None:
                self.continuity.asked(s)
            try:
                driver.send_command(torque_nm=torque_nm[s] * self.wiring.direction[s])
            except MotorFault as fault:
                if self._send_failed(s, "torque command", fault):
                    return
            except ValueError as exc:  # a non-finite torque: send zero instead
                self._pending.append(
                    ExoFault(BusFault.SEND_FAILED, f"{SIDES[s]}: refused to encode {exc}", SIDES[s])
                )
                self.fault_log.append(self._pending[-1])
                with contextlib.suppress(MotorFault):
                    driver.send_command(torque_nm=0.0)

    def _send_zero(self) -> None:
        for s, driver in enumerate(self.drivers):
            if self.bus_lost is not None:
                return
            try:
                driver.send_command(torque_nm=0.0)
            except MotorFault as fault:
                self._send_failed(s, "zero command", fault)

    def _send_failed(self, s: int, what: str, fault: MotorFault) -> bool:
        """Report a failed send in the next reading; True if the bus is gone."""
        bad = self._lost_once(lambda: self.port.send_fault(s, what, fault))
        self._pending.append(bad)
        return bad.fault is BusFault.BUS_LOST
