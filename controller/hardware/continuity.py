"""Position continuity of the hip motors across trials: when the posture check is needed.

Where this sits in the data flow: the AK80-9 counts whole output turns only while it is
powered. After a power-up its output position comes from the single-turn rotor encoder
through the gear, so it may be off by whole rotor turns (40 deg at 9:1). The enable
check of :class:`controller.hardware.exo.CanExoskeleton` therefore compares the first reply's
position with the visit's standing zero - which holds only while the patient stands. On
a running treadmill the patient walks between trials (clinics, and the paper's protocol,
walk tasks back to back), where a hip angle of 25-30 deg is normal. So the check is made
only when the position's history has a break in it, and the history is kept:

* between trials :class:`BusKeeper` (in the controller process) holds the bus open and
  asks both motors :data:`POLL_HZ` times a second with a zero command (out of motor mode
  the firmware answers without acting on it; in motor mode it is zero torque);
* during a trial the 100 Hz loop's replies are the history;
* :class:`PositionContinuity` compares every reply of a motor with the one before, on
  the bus's own receive timestamps (a reader that was late does not make a gap).

A break, after which the next enable checks the posture again:

* a motor that did not answer for more than :data:`MAX_GAP_S` while it was asked (a
  power cycle silences it; a gap in which this host stalled and asked nothing is no
  sign of one);
* a step the motor's own velocity does not explain by half a rotor turn (a power-up that
  landed on another turn; the walking hip's motion over one gap, predicted from the
  velocities at both ends, is off by under 9 deg at :data:`MAX_GAP_S` for a 44 deg range
  at 1.1 strides per second, see :data:`MAX_GAP_S`);
* a new connection to the bus (reconnect, a restarted controller process, another
  device), and the first enable of a visit or after a new zero.

This module imports nothing of the simulator.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Final

import can

from controller.core.config import CanConfig, Config
from controller.hardware.bus_faults import bus_lost_reason
from controller.hardware.motor import Motor, MotorFault, MotorState
from controller.hardware.wiring import motors_from_config

log = logging.getLogger(__name__)

SIDES: Final = ("left", "right")
#: Longest gap between two replies of one motor over which its position still counts as
#: followed. Over a gap ``dt`` a sinusoidal hip angle of amplitude A and angular rate w
#: moves ``2A sin(w dt / 2)``; the trapezoid of the velocities at both ends predicts
#: ``A w dt cos(w dt / 2)``. At 0.25 s, A = 22 deg (a 44 deg walking range, Perry &
#: Burnfield, *Gait Analysis*, 2010, ch. 9) and 1.1 strides per second the difference is
#: under 9 deg: far inside half a rotor turn (20 deg at 9:1), so a turn is told from
#: walking. Longer gaps would blur that line.
MAX_GAP_S: Final = 0.25
#: How often :class:`BusKeeper` asks the motors between trials: ten asks per longest gap,
#: so a host stall of 200 ms still leaves the history whole.
POLL_HZ: Final = 50.0
#: After seeing another host command a motor (zeroing, the direction check from the
#: server's process), the keeper only listens to that motor for this long: two hosts
#: must never command one motor at once. Its replies still feed the history.
FOREIGN_QUIET_S: Final = 0.3


@dataclass(frozen=True)
class _Reply:
    t_s: float
    position_rad: float
    velocity_rad_s: float


def reply_time_s(state: MotorState) -> float:
    """A reply's time on the bus's clock (python-can's receive stamp), else now."""
    return state.timestamp_s if state.timestamp_s > 0.0 else time.time()


class PositionContinuity:
    """Whether both motors' positions have been followed without a break since the
    posture was last checked, and for which visit (see the module docstring)."""

    def __init__(self, gear_ratio: float = 9.0, *, max_gap_s: float = MAX_GAP_S) -> None:
        self.half_turn_rad = math.pi / gear_ratio
        self.max_gap_s = max_gap_s
        self._last: list[_Reply | None] = [None, None]
        #: When each motor was first asked (and has not answered since), on the wall clock
        #: the bus stamps replies with; None: not asked since its last reply.
        self._asked_at: list[float | None] = [None, None]
        self._visit: Hashable | None = None
        self._lock = threading.Lock()
        #: Why the history is broken (None: it is whole).
        self.broken: str | None = "the posture has not been checked on this connection"

    def asked(self, side: int) -> None:
        """A frame was just sent to motor ``side``: it owes a reply."""
        with self._lock:
            if self._asked_at[side] is None:
                self._asked_at[side] = time.time()

    def observe(self, side: int, state: MotorState) -> None:
        """One reply of motor ``side`` (0 left, 1 right)."""
        reply = _Reply(reply_time_s(state), state.position_rad, state.velocity_rad_s)
        with self._lock:
            last, self._last[side] = self._last[side], reply
            asked_at, self._asked_at[side] = self._asked_at[side], None
            if last is None or self.broken is not None:
                return
            gap_s = reply.t_s - last.t_s
            if gap_s < 0.0:
                self._break(f"{SIDES[side]} motor: replies out of order ({gap_s * 1e3:.0f} ms)")
                return
            silent_s = reply.t_s - asked_at if asked_at is not None else 0.0
            if gap_s > self.max_gap_s and silent_s > self.max_gap_s:
                # Asked and silent (a power cycle). A gap in which nobody asked (this host
                # stalled) proves nothing: the step below still catches a turn.
                self._break(
                    f"{SIDES[side]} motor: no reply for {silent_s * 1e3:.0f} ms while asked"
                )
                return
            # Over a short gap the velocities at both ends predict the motion; over a
            # longer one (this host stalled, nobody asked) they do not, and only the step
            # itself is judged.
            predicted = 0.5 * (last.velocity_rad_s + reply.velocity_rad_s) * gap_s
            if gap_s > self.max_gap_s:
                predicted = 0.0
            step = reply.position_rad - last.position_rad - predicted
            if abs(step) > self.half_turn_rad:
                self._break(
                    f"{SIDES[side]} motor: position stepped {math.degrees(step):+.1f} deg more "
                    f"than its velocity explains within {gap_s * 1e3:.0f} ms"
                )

    def lose(self, why: str) -> None:
        """The history is broken for a reason seen elsewhere (bus lost, reconnect)."""
        with self._lock:
            self._break(why)

    def _break(self, why: str) -> None:
        if self.broken is None:
            self.broken = why
            log.info("position continuity lost: %s", why)

    def unknown_for(self, visit: Hashable) -> str | None:
        """None if the positions are followed since a posture check of ``visit``; else
        why the posture must be checked now."""
        with self._lock:
            if self.broken is not None:
                return self.broken
            if visit != self._visit:
                return "first enable of this visit (or since its zero)"
            return None

    def establish(self, visit: Hashable) -> None:
        """The posture was checked for ``visit`` now: follow from here."""
        with self._lock:
            self._visit = visit
            self.broken = None


class BusKeeper:
    """The exoskeleton's bus, held open by the controller process across trials.

    :meth:`take` gives a trial the bus (the kept one, with its history, if it is the same
    bus and still there; otherwise a new connection, whose history starts broken);
    :meth:`hold` stops asking the motors just before the trial enables them;
    :meth:`give_back` starts asking again as soon as the trial's torque is zero, or
    closes a bus that was lost. One thread asks while no trial runs.
    """

    def __init__(
        self,
        cfg: Config,
        open_bus: Callable[[CanConfig], can.BusABC] | None = None,
    ) -> None:
        self.cfg = cfg
        self._open_bus = open_bus or _open_bus
        self._bus: can.BusABC | None = None
        self._bus_cfg: CanConfig | None = None
        self._lost: str | None = None
        self.continuity: PositionContinuity | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def take(self, bus_cfg: CanConfig) -> tuple[can.BusABC, PositionContinuity]:
        """The bus named ``bus_cfg`` and its history; the keeper keeps asking until
        :meth:`hold`."""
        if (
            self._bus is not None
            and self.continuity is not None
            and self._bus_cfg == bus_cfg
            and self._lost is None
        ):
            return self._bus, self.continuity
        self.close()
        bus = self._open_bus(bus_cfg)
        self._bus, self._bus_cfg, self._lost = bus, bus_cfg, None
        self.continuity = PositionContinuity(self.cfg.motors.gear())
        self.continuity.lose("a new connection to the bus")
        return bus, self.continuity

    def hold(self) -> None:
        """Stop asking (the trial's exoskeleton drives the bus from now on)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(2.0)

    def give_back(self, bus: can.BusABC, *, lost: str | None) -> None:
        """The trial no longer sends: ask the motors again, or close the bus if ``lost``.
        Idempotent."""
        if bus is not self._bus:
            with contextlib.suppress(Exception):
                bus.shutdown()
            return
        if lost is not None:
            self._lost = lost
            if self.continuity is not None:
                self.continuity.lose(f"the bus was lost ({lost})")
            self.close()
            return
        if self._thread is not None:
            return
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._ask, args=(bus, self._stop), name="bus-keeper", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        self.hold()
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def _ask(self, bus: can.BusABC, stop: threading.Event) -> None:
        continuity = self.continuity
        assert continuity is not None
        drivers = motors_from_config(bus, self.cfg.motors)
        period_s = 1.0 / POLL_HZ
        quiet_until = [0.0 for _ in drivers]
        next_s = time.monotonic()
        while not stop.wait(max(0.0, next_s - time.monotonic())):
            now = time.monotonic()
            next_s = max(next_s + period_s, now)
            try:
                while (msg := bus.recv(timeout=0.0)) is not None:
                    side = _foreign_command(msg, drivers)
                    if side is not None:
                        quiet_until[side] = time.monotonic() + FOREIGN_QUIET_S
                        continue
                    _observe(msg, drivers, continuity)
                for side, driver in enumerate(drivers):
                    if time.monotonic() >= quiet_until[side]:
                        continuity.asked(side)
                        driver.send_command(torque_nm=0.0)
            except (can.CanError, OSError, MotorFault) as error:
                why = bus_lost_reason(error) or str(error)
                self._lost = why
                continuity.lose(f"the bus failed between trials ({why})")
                log.warning("bus keeper: %s; the next trial opens the bus again", why)
                return


def _open_bus(bus_cfg: CanConfig) -> can.BusABC:
    from controller.hardware.bringup import open_bus

    return open_bus(bus_cfg, timeout_s=5.0)


def _foreign_command(msg: can.Message, drivers: list[Motor]) -> int | None:
    """The side whose motor another host commands with ``msg`` (a frame on the motor's
    own id that is not its reply; our own frames are not echoed back), else None."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
        return None
    for side, d in enumerate(drivers):
        if msg.arbitration_id == d.motor_id and (len(msg.data) != 8 or msg.data[0] != d.motor_id):
            return side
    return None


def _observe(msg: can.Message, drivers: list[Motor], continuity: PositionContinuity) -> None:
    for side, driver in enumerate(drivers):
        try:
            state = driver.accept_frame(msg)
        except MotorFault as fault:
            state = fault.state  # an error code still reports the position
        if state is not None:
            continuity.observe(side, state)
            return
