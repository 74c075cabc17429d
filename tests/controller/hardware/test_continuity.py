"""Position continuity across trials: the posture check fires on a real power-up offset,
never on a walking hip, on python-can's ``virtual`` bus with simulated AK80-9s.

The controller's keeper (:class:`controller.hardware.continuity.BusKeeper`) holds the bus
between trials and asks the motors; each trial enables the motors as the controller
process does (take, hold, enter, give back once torque is zero).
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Iterator

import can
import pytest

from controller.core.config import Config
from controller.hardware.bus_faults import BusFault, BusFaultError
from controller.hardware.continuity import BusKeeper, PositionContinuity
from controller.hardware.exo import CanExoskeleton
from controller.hardware.motor import MotorState
from controller.hardware.motor_models import MitLimits
from controller.sim.sim_motor import SimulatedAK80, SimulatedMotorBus

_channels = itertools.count()
#: A walking hip angle far from standing (the issue's 26.9 deg).
WALKING_DEG = 28.0


class Walker:
    """Two simulated motors whose joints a patient thread moves, and a keeper's bus."""

    def __init__(self) -> None:
        channel = f"continuity-{next(_channels)}"
        self.motor_bus = can.Bus(interface="virtual", channel=channel)
        self.motors = [SimulatedAK80(self.motor_bus, i) for i in (1, 2)]
        self.server = SimulatedMotorBus(self.motor_bus, self.motors)
        self.server.start()
        self.channel = channel
        self.target_deg = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._move, daemon=True)
        self._thread.start()
        self.keeper = BusKeeper(Config(), open_bus=lambda _cfg: self.open_bus())

    def open_bus(self) -> can.BusABC:
        return can.Bus(interface="virtual", channel=self.channel)

    def _move(self) -> None:
        """The hip moves towards ``target_deg`` at up to 200 deg/s (a walking hip's
        speed), reporting its true velocity."""
        angle, last = 0.0, time.monotonic()
        while not self._stop.wait(0.005):
            now = time.monotonic()
            dt, last = now - last, now
            step = max(-200.0 * dt, min(200.0 * dt, self.target_deg - angle))
            angle += step
            velocity = math.radians(step / dt) if dt > 0 else 0.0
            for motor in self.motors:
                motor.set_joint_state(math.radians(angle), velocity)

    def trial(self, visit: object = "visit-1") -> CanExoskeleton:
        """Enable as the controller process does; raises BusFaultError as it would."""
        cfg = Config()
        bus, continuity = self.keeper.take(cfg.can)
        exo = CanExoskeleton.from_config(bus, cfg, continuity=continuity)
        exo.visit = visit
        self.keeper.hold()
        try:
            exo.enter()
        except BusFaultError:
            self.keeper.give_back(bus, lost=exo.bus_lost)
            raise
        for _ in range(20):  # a short trial at 100 Hz
            exo.read()
            exo.send((0.0, 0.0))
            time.sleep(0.01)
        exo.exit()
        self.keeper.give_back(bus, lost=exo.bus_lost)
        return exo

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.keeper.close()
        self.server.stop()
        self.motor_bus.shutdown()


@pytest.fixture
def walker() -> Iterator[Walker]:
    w = Walker()
    yield w
    w.close()


def test_a_trial_starts_while_the_patient_walks(walker: Walker) -> None:
    first = walker.trial()
    assert first.posture_checked is not None  # a new connection: standing, checked
    walker.target_deg = WALKING_DEG  # walking between trials
    time.sleep(0.4)
    second = walker.trial()  # must not raise position_offset
    assert second.posture_checked is None
    assert math.degrees(second.last_state[0].position_rad) == pytest.approx(WALKING_DEG, abs=1)


def test_without_the_history_a_walking_hip_is_taken_for_an_offset(walker: Walker) -> None:
    """What the history fixes: the posture check alone cannot tell 28 deg of walking
    from a rotor turn."""
    walker.target_deg = WALKING_DEG
    time.sleep(0.3)
    bus = walker.open_bus()
    try:
        exo = CanExoskeleton.from_config(bus, Config())
        with pytest.raises(BusFaultError) as info:
            exo.enter()
        assert info.value.fault is BusFault.POSITION_OFFSET
    finally:
        bus.shutdown()


def test_a_power_cycle_with_a_rotor_turn_is_still_caught(walker: Walker) -> None:
    walker.trial()
    walker.motors[0].power_cycle(0.5, rotor_turns=1)
    walker.motors[1].power_cycle(0.5, rotor_turns=0)
    time.sleep(0.8)  # powered again, answering the keeper
    with pytest.raises(BusFaultError) as info:
        walker.trial()
    assert info.value.fault is BusFault.POSITION_OFFSET and info.value.side == "left"
    assert "+40.0 deg" in str(info.value) and "while asked" in str(info.value)


def test_a_rotor_turn_without_silence_is_caught_by_its_step() -> None:
    c = PositionContinuity(9.0)
    c.establish("v")
    c.observe(0, MotorState(1, 0.30, 1.0, 0.0, 30.0, timestamp_s=100.00))
    c.observe(0, MotorState(1, 0.32, 1.0, 0.0, 30.0, timestamp_s=100.02))  # walking
    assert c.unknown_for("v") is None
    c.observe(0, MotorState(1, 0.34 + 2 * math.pi / 9, 1.0, 0.0, 30.0, timestamp_s=100.04))
    assert c.unknown_for("v") is not None and "stepped +40.0 deg" in (c.broken or "")


def test_a_new_visit_or_zero_checks_the_posture_again(walker: Walker) -> None:
    walker.trial("visit-1")
    again = walker.trial("visit-1")
    assert again.posture_checked is None
    other = walker.trial("visit-2")
    assert other.posture_checked == "first enable of this visit (or since its zero)"


def other_frame(driver: object) -> bytes:
    from controller.hardware.ak80_9 import MitCommand, encode_command

    return encode_command(MitCommand(kd_nm_s_per_rad=0.5), MitLimits())


def test_another_host_commanding_the_motors_quiets_the_keeper(walker: Walker) -> None:
    """Zeroing or the direction check run from the server's process: the keeper must not
    command the motors at the same time, and their replies keep the history whole."""
    walker.trial()
    other = walker.open_bus()
    tap = walker.open_bus()
    try:
        from controller.hardware.ak80_9 import AK80Driver

        driver = AK80Driver(other, 1)
        time.sleep(0.1)
        while tap.recv(timeout=0.0) is not None:
            pass
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            # Damping only (out of motor mode it does nothing): told apart from the keeper's.
            driver.send_command(kd_nm_s_per_rad=0.5)
            time.sleep(0.01)
        mine = bytes(other_frame(driver))
        keeper = {1: 0, 2: 0}
        while (msg := tap.recv(timeout=0.0)) is not None:
            if msg.arbitration_id in keeper and bytes(msg.data) != mine:
                keeper[msg.arbitration_id] += 1
        # Motor 1: at most what the keeper had in flight when it saw the first command;
        # motor 2, which nobody else commands: still asked, ~25 times in 0.5 s.
        assert keeper[1] <= 2 and keeper[2] >= 10
    finally:
        other.shutdown()
        tap.shutdown()
    assert walker.trial().posture_checked is None
