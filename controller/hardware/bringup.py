"""Bring-up of the real exoskeleton: open the bus, check the motors, zero, check directions.

Where this sits in the data flow: before the first trial of a lab (and at every donning),
a clinician runs these steps through ``hipexo hw check`` or the clinic server; each is a
plain function of the config and a python-can bus (no printing, no input), so the CLI,
the API and the tests call the same code, against ``can0``, socketcand or a ``virtual``
bus. A lab's procedure:

1. :func:`open_bus` - the configured interface and channel; a missing one fails within
   10 s with a message naming it and how to bring it up.
2. :func:`hw_check` - each motor answers a zero command (no torque: the motors are not in
   motor mode) with its id, position, temperature and error code; one :class:`Check`
   per fact, each with its verdict.
3. :func:`zero_encoders` - the patient stands upright, both motors set their current
   position as zero. The AK80-9's output position after power-up is ambiguous by a rotor
   turn (40 deg at 9:1), so this is done at every donning; the exoskeleton refuses to
   enable a motor more than half a rotor turn from its zero
   (:class:`controller.hardware.exo.CanExoskeleton`).
4. :func:`direction_check` - per side, a small slow pulse (at most 2 N·m for at most
   0.5 s) with the leg relaxed (patient seated, or standing on the other leg holding the
   rails); the encoder's motion is reported against the commanded direction. The pulse
   goes through the loop's own :class:`~controller.control.safety.TorqueGuard` (the clinic's
   torque limit, the slew limit, the fade-in and fade-out) and stops at zero torque on the
   tick an E-STOP is seen.
   What it can and cannot show: the motor's encoder and its torque share the motor's
   frame, so the encoder alone proves that the motor is enabled, moves the leg, and that
   torque and encoder agree in sign (a firmware direction setting can break that); that
   positive means *flexion* of *this* hip (``[motors] direction``, and left/right ids)
   the clinician confirms by eye during the pulse: the named hip must flex.

Every step that drives a motor ends at zero torque and out of motor mode, also when it
fails.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Protocol

import can

from controller.control.safety import TorqueGuard, torque_limit_nm
from controller.core.config import CanConfig, Config
from controller.hardware.ak80_9 import fault_kind_for_error_code
from controller.hardware.bus_faults import BusFault, BusFaultError
from controller.hardware.motor import Motor, MotorBus, MotorFault, MotorState
from controller.hardware.wiring import ENABLE_WAIT_S, ExoWiring, motors_from_config

SIDES: Final = ("left", "right")
#: A missing interface or channel must be reported within this long.
OPEN_TIMEOUT_S: Final = 10.0
#: Largest pulse of the direction check.
MAX_CHECK_TORQUE_NM: Final = 2.0
MAX_CHECK_DURATION_S: Final = 0.5
#: Shortest pulse: ten ticks at 100 Hz. The guard fades the torque in over 0.2 s, so a
#: shorter pulse never reaches half its torque, and under a tick it is no pulse at all
#: (``duration_s: 1e-300`` was accepted once). A physical floor, not a preference.
MIN_CHECK_DURATION_S: Final = 0.1
#: Smallest hip motion (deg) that counts as a movement in the direction check; the
#: encoder resolves 0.02 deg, a relaxed leg moves degrees under the pulse.
MIN_MOTION_DEG: Final = 0.5
#: Plausible motor temperature at bring-up (deg C): the AK80-9's operating range is
#: -20..50 deg C ambient (CubeMars datasheet); a winding above 80 deg C at rest is not
#: a motor that should start a trial.
TEMPERATURE_RANGE_C: Final = (-20.0, 80.0)
#: After set-zero the motor must read within this of zero (deg).
ZERO_TOLERANCE_DEG: Final = 0.5


class BringUpError(RuntimeError):
    """A bring-up step cannot be done; the message says what and how to fix it."""


class StoppedByEStop(BringUpError):
    """The E-STOP was pressed during a bring-up step; the motor is at zero torque."""


class _Flag(Protocol):
    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = ..., /) -> bool: ...


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'}  {self.name}: {self.detail}"


@dataclass(frozen=True)
class DirectionResult:
    side: str
    torque_nm: float
    duration_s: float
    #: Hip motion during the pulse (hip frame, deg; the largest excursion from the start).
    motion_deg: float
    #: +1 / -1: the hip moved with / against the configured sign; 0: it did not move.
    measured_sign: int
    configured_direction: float
    #: True when the hip moved in the direction of the commanded torque.
    agrees: bool
    detail: str


# --------------------------------------------------------------------------- open


def open_bus(can_cfg: CanConfig, *, timeout_s: float = OPEN_TIMEOUT_S) -> can.BusABC:
    """Open the configured bus, or raise :class:`BringUpError` within ``timeout_s``."""
    interface, channel = can_cfg.interface, can_cfg.channel
    if interface == "socketcan":
        _check_socketcan(channel, can_cfg.bitrate)
    elif interface == "socketcand":
        host = str(can_cfg.options.get("host", "127.0.0.1"))
        port = int(can_cfg.options.get("port", 29536))
        _check_tcp(host, port, channel, min(timeout_s, 5.0))
    result: list[can.BusABC] = []
    errors: list[BaseException] = []

    def build() -> None:
        try:
            kwargs: dict[str, Any] = dict(can_cfg.bus_kwargs())
            result.append(can.Bus(**kwargs))
        except BaseException as error:  # reported to the caller below
            errors.append(error)

    worker = threading.Thread(target=build, name="hipexo-open-bus", daemon=True)
    worker.start()
    worker.join(timeout_s)
    if worker.is_alive():
        raise BringUpError(
            f"CAN interface {interface!r} channel {channel!r} did not open within {timeout_s:.0f} s"
        )
    if errors:
        raise BringUpError(
            f"could not open CAN interface {interface!r} channel {channel!r}: {errors[0]}"
            + _how_to(interface, channel, can_cfg.bitrate)
        ) from errors[0]
    return result[0]


def _how_to(interface: str, channel: str, bitrate: int) -> str:
    if interface == "socketcan":
        return f"; bring it up with: sudo ip link set {channel} up type can bitrate {bitrate}"
    if interface == "socketcand":
        return "; is socketcand (or hipexo sim-device) running on the configured host and port?"
    return ""


def _check_socketcan(channel: str, bitrate: int) -> None:
    net = Path("/sys/class/net") / channel
    if not net.exists():
        raise BringUpError(
            f"socketcan channel {channel!r} does not exist on this computer (no CAN adapter "
            f"named {channel}); connect the adapter, then bring it up with: "
            f"sudo ip link set {channel} up type can bitrate {bitrate}"
        )
    state = (net / "operstate").read_text().strip() if (net / "operstate").exists() else ""
    flags = (net / "flags").read_text().strip() if (net / "flags").exists() else "0x0"
    if state == "down" or not int(flags, 16) & 0x1:  # IFF_UP
        raise BringUpError(
            f"socketcan channel {channel!r} is down; bring it up with: "
            f"sudo ip link set {channel} up type can bitrate {bitrate}"
        )


def _check_tcp(host: str, port: int, channel: str, timeout_s: float) -> None:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as error:
        raise BringUpError(
            f"socketcand channel {channel!r} at {host}:{port} is unreachable ({error}); "
            "is socketcand (or hipexo sim-device --port N) running there?"
        ) from error


# --------------------------------------------------------------------------- check


def hw_check(cfg: Config, bus: can.BusABC) -> list[Check]:
    """Each motor answers a zero command: id, position, temperature, error code, bus errors.

    No torque is applied (the motors stay out of motor mode). One :class:`Check` per
    fact; all must pass before a trial.
    """
    port = _port(cfg, bus)
    wiring = ExoWiring.from_config(cfg.motors)
    checks = [Check("bus", True, f"{cfg.can.interface} channel {cfg.can.channel} open")]
    errors_seen = port.bus_errors
    for s, driver in enumerate(port.motors):
        side = SIDES[s]
        try:
            state = _exchange(port, s, "zero command", _zero)
        except BusFaultError as error:
            checks.append(Check(f"{side} motor answers (id {driver.motor_id})", False, str(error)))
            continue
        checks.append(
            Check(
                f"{side} motor answers (id {driver.motor_id})",
                True,
                f"position {math.degrees(state.position_rad):+.2f} deg, "
                f"temperature {state.temperature_c:.0f} C, error code {state.error_code}",
            )
        )
        checks.append(
            Check(
                f"{side} motor error code",
                state.error_code == 0,
                "0 (none)" if state.error_code == 0 else f"{state.error_code}: {_code(state)}",
            )
        )
        lo, hi = TEMPERATURE_RANGE_C
        checks.append(
            Check(
                f"{side} motor temperature",
                lo <= state.temperature_c <= hi,
                f"{state.temperature_c:.0f} C (plausible {lo:.0f}..{hi:.0f} C)",
            )
        )
        hip = math.degrees(state.position_rad) * wiring.direction[s]
        tol = cfg.motors.standing_tolerance_deg
        checks.append(
            Check(
                f"{side} hip position",
                abs(hip) <= tol,
                f"{hip:+.1f} deg from the standing zero (within ±{tol:.0f} deg with the patient "
                "standing"
                + (")" if abs(hip) <= tol else "; zero the encoders with the patient standing)"),
            )
        )
        speed = abs(math.degrees(state.velocity_rad_s))
        checks.append(
            Check(
                f"{side} motor velocity",
                speed <= 90.0,
                f"{speed:.1f} deg/s (at rest: at most 90 deg/s)",
            )
        )
    checks.append(
        Check(
            "bus errors",
            not errors_seen,
            "no error frames" if not errors_seen else "; ".join(errors_seen),
        )
    )
    return checks


def _code(state: MotorState) -> str:
    kind = fault_kind_for_error_code(state.error_code)
    return str(kind) if kind is not None else "none"


# --------------------------------------------------------------------------- zero


def zero_encoders(bus: can.BusABC, cfg: Config) -> tuple[float, float]:
    """Set each motor's current position as its zero (patient standing upright).

    Returns the offsets (left, right) in hip degrees: what each hip read just before
    zeroing, i.e. how far the old zero was from standing. Raises
    :class:`BusFaultError` if a motor does not answer or does not read zero afterwards.
    """
    port = _port(cfg, bus)
    wiring = ExoWiring.from_config(cfg.motors)
    offsets: list[float] = []
    for s in range(len(port.motors)):
        before = _exchange(port, s, "zero command", _zero)
        after = _exchange(port, s, "set zero", lambda m: m.send_set_zero())
        # Some firmware answers the set-zero frame with the position before zeroing; the
        # next exchange shows the new zero.
        if abs(math.degrees(after.position_rad)) > ZERO_TOLERANCE_DEG:
            after = _exchange(port, s, "zero command", _zero)
        if abs(math.degrees(after.position_rad)) > ZERO_TOLERANCE_DEG:
            raise BusFaultError(
                BusFault.POSITION_OFFSET,
                f"{SIDES[s]} motor reads {math.degrees(after.position_rad):+.2f} deg after "
                "set-zero (expected 0)",
                SIDES[s],
            )
        offsets.append(math.degrees(before.position_rad) * wiring.direction[s])
    return offsets[0], offsets[1]


def read_standing(bus: can.BusABC, cfg: Config) -> tuple[float, float]:
    """Both hips' readings (deg, hip frame) with the patient standing, nothing changed.

    The zero of a visit in software: the motors keep their own zero, every trial of the
    visit subtracts these readings, so the reference survives a motor's power cycle
    (which the enable check then catches if it moved by a rotor turn).
    """
    port = _port(cfg, bus)
    wiring = ExoWiring.from_config(cfg.motors)
    out = [
        math.degrees(_exchange(port, s, "zero command", _zero).position_rad) * wiring.direction[s]
        for s in range(len(port.motors))
    ]
    return out[0], out[1]


# --------------------------------------------------------------------------- direction


def direction_check(
    bus: can.BusABC,
    cfg: Config,
    side: str,
    torque_nm: float = 1.5,
    duration_s: float = 0.4,
    *,
    estop: _Flag | None = None,
) -> DirectionResult:
    """A small, slow torque pulse on one hip; the motion's sign against the command.

    ``torque_nm`` (hip frame, positive = flexion as configured): at most 2 N·m and at
    most the torque limit (:func:`~controller.control.safety.torque_limit_nm`); ``duration_s``: at
    most 0.5 s. Enters motor mode on that motor only, commands the torque through a
    :class:`~controller.control.safety.TorqueGuard` at the control rate for ``duration_s`` (fading
    in, then out), and always ends with zero torque and the motor out of motor mode.
    ``estop`` set - before or during the pulse - zeroes the torque on that tick and raises
    :class:`StoppedByEStop`. See the module docstring for what the result can show.
    """
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if not (math.isfinite(torque_nm) and 0.0 < abs(torque_nm) <= MAX_CHECK_TORQUE_NM):
        raise ValueError(
            f"direction check torque must be non-zero and at most {MAX_CHECK_TORQUE_NM} N·m "
            f"in magnitude, got {torque_nm}"
        )
    if not (
        math.isfinite(duration_s) and MIN_CHECK_DURATION_S <= duration_s <= MAX_CHECK_DURATION_S
    ):
        raise ValueError(
            f"direction check duration must be in [{MIN_CHECK_DURATION_S}, "
            f"{MAX_CHECK_DURATION_S}] s, got {duration_s}"
        )
    limit = torque_limit_nm(cfg)
    if abs(torque_nm) > limit:
        raise ValueError(
            f"direction check torque {torque_nm} N·m exceeds the torque limit {limit} N·m "
            "(the lower of [clinic] and [control] torque_limit_nm)"
        )
    s = SIDES.index(side)
    port = _port(cfg, bus)
    direction = cfg.motors.direction[s]
    if estop is not None and estop.is_set():
        raise StoppedByEStop("the E-STOP is latched: no direction check")
    start = _exchange(port, s, "zero command", _zero)
    p0 = start.position_rad
    excursion = 0.0
    guard = TorqueGuard.from_config(cfg)
    period_s = 1.0 / cfg.control.rate_hz
    try:
        _exchange(port, s, "enter motor mode", lambda m: m.send_enable())
        t0 = time.monotonic()
        k = 0
        fading = False
        while True:
            fading = fading or time.monotonic() - t0 >= duration_s
            if estop is not None and estop.is_set():
                guard.latch_fault()
                _exchange(port, s, "zero command", _zero)  # zero on this tick
                raise StoppedByEStop(
                    f"the E-STOP stopped the {side} direction check; torque is zero"
                )
            command = guard.fade_out() if fading else guard(torque_nm, True)
            state = _exchange(port, s, "torque", _torque(command * direction))
            moved = (state.position_rad - p0) * direction
            if abs(moved) > abs(excursion):
                excursion = moved
            if fading and command == 0.0:
                break
            k += 1
            delay = t0 + k * period_s - time.monotonic()
            if delay > 0 and estop is not None:
                estop.wait(delay)  # an E-STOP wakes the pulse at once
            elif delay > 0:
                time.sleep(delay)
    finally:
        _stop_motor(port, s)
    motion_deg = math.degrees(excursion)
    measured = 0 if abs(motion_deg) < MIN_MOTION_DEG else (1 if motion_deg > 0 else -1)
    wanted = 1 if torque_nm > 0 else -1
    agrees = measured == wanted
    if measured == 0:
        detail = (
            f"the {side} hip did not move (|motion| {abs(motion_deg):.2f} deg < "
            f"{MIN_MOTION_DEG} deg): motor not enabled, leg blocked, or pulse too small"
        )
    elif agrees:
        detail = (
            f"the {side} hip moved {motion_deg:+.1f} deg for {torque_nm:+.1f} N·m: torque and "
            f"encoder agree; confirm by eye that the {side} hip "
            + ("flexed" if torque_nm > 0 else "extended")
        )
    else:
        detail = (
            f"the {side} hip moved {motion_deg:+.1f} deg against {torque_nm:+.1f} N·m: the "
            "motor's encoder counts against its torque (check the firmware's direction "
            "setting); do not run trials"
        )
    return DirectionResult(
        side, torque_nm, duration_s, motion_deg, measured, direction, agrees, detail
    )


# --------------------------------------------------------------------------- internals


#: Error-frame faults that end a bring-up step; the others are reported by hw_check.
_FATAL: Final = frozenset({BusFault.BUS_OFF, BusFault.NO_ACK})


def _port(cfg: Config, bus: can.BusABC) -> MotorBus:
    motors = motors_from_config(bus, cfg.motors)
    return MotorBus(bus, motors, SIDES, wait_s=max(ENABLE_WAIT_S, cfg.motors.reply_timeout_s))


def _zero(motor: Motor) -> None:
    motor.send_command(torque_nm=0.0)


def _torque(torque_nm: float) -> Callable[[Motor], None]:
    def send(motor: Motor) -> None:
        motor.send_command(torque_nm=torque_nm)

    return send


def _exchange(
    port: MotorBus, s: int, what: str, send: Callable[[Motor], None], tries: int = 3
) -> MotorState:
    """One frame to motor ``s`` and its reply (``tries`` tries, stale frames dropped first).

    Error frames seen go to ``port.bus_errors``; a bus-off or no-ACK one raises. A reply
    with an error code is returned: the caller's checks report it.
    """
    return port.exchange(
        send,
        what,
        only=[s],
        tries=tries,
        discard=True,
        fatal=_FATAL,
        error_codes_are_faults=False,
    )[0]


def _stop_motor(port: MotorBus, s: int) -> None:
    """Zero torque, then leave motor mode; best effort, never raises."""
    motor = port.motors[s]
    with contextlib.suppress(MotorFault):
        motor.send_command(torque_nm=0.0)
    time.sleep(0.002)
    with contextlib.suppress(MotorFault):
        motor.send_disable()
    time.sleep(0.002)
    port.drain_quietly()
