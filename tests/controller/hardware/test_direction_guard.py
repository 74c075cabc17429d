"""The direction check's pulse goes through the loop's torque guard: the clinic's limit,
the fade, and zero torque on the tick an E-STOP is pressed (python-can ``virtual`` bus,
simulated AK80-9 motors)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import pytest

from controller.core.config import Config
from controller.hardware.ak80_9 import decode_command, parse_special
from controller.hardware.bringup import StoppedByEStop, direction_check
from controller.hardware.motor_models import MitLimits
from tests.controller._sim_rig import SimRig

LIMITS = MitLimits()


@pytest.fixture
def rig() -> Iterator[SimRig]:
    r = SimRig()
    yield r
    r.close()


def _torques(rig: SimRig) -> list[tuple[float, float]]:
    """(time, torque) of every torque command the motors' side saw."""
    out = []
    for msg in rig.sent():
        data = bytes(msg.data)
        if parse_special(data) is None and len(data) == 8:
            out.append((msg.timestamp, decode_command(data, LIMITS).torque_nm))
    return out


def test_the_pulse_holds_the_clinic_limit_and_fades(rig: SimRig) -> None:
    base = Config()
    cfg = replace(base, clinic=replace(base.clinic, torque_limit_nm=0.8))
    with pytest.raises(ValueError, match="torque limit 0.8 N·m"):
        direction_check(rig.bus, cfg, "left", torque_nm=1.5)
    rig.sent()
    result = direction_check(rig.bus, cfg, "left", torque_nm=0.8, duration_s=0.4)
    assert result.torque_nm == 0.8
    torques = [tq for _, tq in _torques(rig)]
    # The frame quantizes torque to 12 bits over +-18 N·m (0.009 N·m).
    assert max(abs(tq) for tq in torques) <= 0.8 + 0.01
    assert 0.0 < abs(torques[1]) <= 0.8 / 20 + 0.01  # the guard's fade-in, not a step
    assert torques[-1] == pytest.approx(0.0, abs=0.01)


def test_an_estop_during_the_pulse_zeroes_torque_within_a_tick(rig: SimRig) -> None:
    estop = threading.Event()
    pressed: list[float] = []

    def press() -> None:
        time.sleep(0.25)
        pressed.append(time.time())
        estop.set()

    presser = threading.Thread(target=press)
    presser.start()
    rig.sent()
    with pytest.raises(StoppedByEStop, match="E-STOP"):
        direction_check(rig.bus, Config(), "right", torque_nm=1.5, duration_s=0.5, estop=estop)
    presser.join()
    frames = _torques(rig)
    at = pressed[0]
    before = [tq for ts, tq in frames if ts < at]
    after = [(ts, tq) for ts, tq in frames if ts >= at]
    assert max(abs(tq) for tq in before) > 1.0  # it was pushing when the E-STOP came
    assert after and after[0][1] == pytest.approx(0.0, abs=0.01)
    assert after[0][0] - at < 0.01  # the next frame, within one 10 ms tick, is zero
    assert all(abs(tq) < 0.01 for _, tq in after)
    assert not rig.motors[1].in_motor_mode


def test_a_latched_estop_refuses_the_pulse(rig: SimRig) -> None:
    estop = threading.Event()
    estop.set()
    with pytest.raises(StoppedByEStop):
        direction_check(rig.bus, Config(), "left", estop=estop)
    assert not any(abs(tq) > 0 for _, tq in _torques(rig))
