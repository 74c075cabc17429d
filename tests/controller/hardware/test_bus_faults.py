"""Bus faults as real buses fail, on python-can's ``virtual`` bus with simulated AK80-9s.

Each case drives :class:`controller.hardware.exo.CanExoskeleton` as the runtime does (``enter``,
then ``read``/``send`` per tick) and checks the named fault, that no torque was commanded
where enabling failed, and that the motors end out of motor mode.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from controller.core.config import Config
from controller.hardware.ak80_9 import MotorError, decode_command, parse_special
from controller.hardware.bus_faults import (
    BusFault,
    BusFaultError,
    classify_error_frame,
)
from controller.hardware.exo import CanExoskeleton
from controller.hardware.motor_models import MitLimits
from tests.controller._sim_rig import SimRig

LIMITS = MitLimits()
MakeRig = Callable[..., SimRig]


@pytest.fixture
def make_rig() -> Iterator[MakeRig]:
    rigs: list[SimRig] = []

    def make(*args: Any, **kwargs: Any) -> SimRig:
        rigs.append(SimRig(*args, **kwargs))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def exo_for(rig: SimRig, **kwargs: Any) -> CanExoskeleton:
    return CanExoskeleton.from_config(rig.bus, Config(), **kwargs)


def torques_sent(frames: list[can.Message]) -> list[float]:
    return [
        decode_command(bytes(m.data), LIMITS).torque_nm
        for m in frames
        if parse_special(bytes(m.data)) is None
    ]


def is_zero(torques: list[float], n: int) -> bool:
    """``n`` torques, each zero to within the codec's quantization."""
    return len(torques) == n and all(abs(t) <= LIMITS.torque_step_nm for t in torques)


def settle() -> None:
    """Let the motors' thread act on the frames already sent."""
    time.sleep(0.05)


def enter_fails(exo: CanExoskeleton, fault: BusFault) -> BusFaultError:
    with pytest.raises(BusFaultError) as info:
        exo.enter()
    assert info.value.fault is fault, info.value
    assert not exo.enabled
    assert exo.fault_log[-1].fault is fault
    settle()
    return info.value


def ticks(exo: CanExoskeleton, n: int, torque: float = 0.0) -> list[str]:
    faults: list[str] = []
    for _ in range(n):
        faults += exo.read().faults
        exo.send((torque, torque))
        time.sleep(0.01)
    return faults


# --------------------------------------------------------------------------- enabling


def test_enable_sends_a_zero_command_before_motor_mode_and_confirms(make_rig: MakeRig) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    assert exo.enabled and all(m.in_motor_mode for m in rig.motors)
    sent = rig.sent()
    for motor_id in (1, 2):
        frames = [m for m in sent if m.arbitration_id == motor_id]
        first = bytes(frames[0].data)
        assert parse_special(first) is None, "the first frame must be a command, not enter"
        assert decode_command(first, LIMITS).torque_nm == pytest.approx(0.0, abs=0.01)
        specials = [parse_special(bytes(m.data)) for m in frames]
        enter_at = next(i for i, s in enumerate(specials) if s is not None)
        assert enter_at >= 1
        # Zero-torque commands confirm motor mode after the enter frame.
        assert len(frames) - enter_at - 1 >= 3
        # Everything sent while enabling is zero torque: no kick.
        assert all(abs(t) < 0.01 for t in torques_sent(frames))
    exo.exit()
    settle()
    assert not any(m.in_motor_mode for m in rig.motors)


def test_a_motor_that_never_answers_is_silent(make_rig: MakeRig) -> None:
    rig = make_rig(motor_ids=(1,))  # the right motor (id 2) is missing
    exo = exo_for(rig)
    error = enter_fails(exo, BusFault.MOTOR_SILENT)
    assert error.side == "right" and "id 2" in str(error)
    assert not rig.motors[0].in_motor_mode


def test_a_motor_on_the_wrong_id_is_silent(make_rig: MakeRig) -> None:
    rig = make_rig(motor_ids=(1, 3))
    error = enter_fails(exo_for(rig), BusFault.MOTOR_SILENT)
    assert "another CAN id" in str(error) and "expected id 2" in str(error)


def test_a_motor_in_servo_mode_is_silent(make_rig: MakeRig) -> None:
    rig = make_rig(per_motor={1: {"servo_mode": True}})
    error = enter_fails(exo_for(rig), BusFault.MOTOR_SILENT)
    assert error.side == "left" and "servo mode" in str(error)


def test_a_motor_that_answers_but_does_not_enter_motor_mode(make_rig: MakeRig) -> None:
    rig = make_rig(per_motor={2: {"ignores_enter": True}})
    error = enter_fails(exo_for(rig), BusFault.MOTOR_NOT_ENABLED)
    assert error.side == "right"
    # The motor that did enter was sent back out of motor mode.
    assert not rig.motors[0].in_motor_mode


def test_an_error_code_at_enable_is_a_motor_error(make_rig: MakeRig) -> None:
    rig = make_rig()
    rig.motors[1].inject_error(MotorError.UNDER_VOLTAGE)
    error = enter_fails(exo_for(rig), BusFault.MOTOR_ERROR)
    assert "under_voltage" in str(error)
    assert not any(m.in_motor_mode for m in rig.motors)


def test_a_rotor_turn_after_power_up_refuses_to_enable_until_zeroed(make_rig: MakeRig) -> None:
    from controller.hardware.bringup import zero_encoders

    rig = make_rig(per_motor={1: {"power_up_offset_rad": 2 * math.pi / 9}})
    exo = exo_for(rig)
    error = enter_fails(exo, BusFault.POSITION_OFFSET)
    assert error.side == "left" and "+40.0 deg" in str(error)
    assert not any(m.in_motor_mode for m in rig.motors)
    enter_fails(exo, BusFault.POSITION_OFFSET)  # still, until re-zeroed
    offsets = zero_encoders(rig.bus, Config())
    assert offsets[0] == pytest.approx(40.0, abs=0.5) and abs(offsets[1]) < 0.5
    exo.enter()
    assert exo.enabled
    exo.exit()


def test_the_position_check_can_be_skipped_for_a_walking_start(make_rig: MakeRig) -> None:
    rig = make_rig(per_motor={1: {"power_up_offset_rad": 2 * math.pi / 9}})
    exo = exo_for(rig, check_standing=False)
    exo.enter()
    assert exo.enabled
    exo.exit()


# --------------------------------------------------------------------------- running


def _error_frame(cls: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=cls, is_error_frame=True, data=data, is_extended_id=False)


@pytest.mark.parametrize(
    ("cls", "data", "fault"),
    [
        (0x040, bytes(8), BusFault.BUS_OFF),
        (0x020, bytes(8), BusFault.NO_ACK),
        (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]), BusFault.CONTROLLER_PASSIVE),
        (0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0]), BusFault.CONTROLLER_PASSIVE),
        (0x001, bytes(8), BusFault.SEND_FAILED),
    ],
)
def test_error_frames_become_named_faults(
    make_rig: MakeRig, cls: int, data: bytes, fault: BusFault
) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    assert ticks(exo, 5) == []
    rig.inject(_error_frame(cls, data))
    faults = ticks(exo, 3)
    assert any(f.startswith(f"{fault}: ") for f in faults), faults
    assert exo.error_frames == 1
    exo.exit()


def test_harmless_error_frames_are_counted_not_faults() -> None:
    assert classify_error_frame(_error_frame(0x002)) is None  # lost arbitration
    assert classify_error_frame(_error_frame(0x004, bytes([0, 0x40, 0, 0, 0, 0, 0, 0]))) is None
    assert classify_error_frame(_error_frame(0x100)) is None  # restarted
    ordinary = can.Message(arbitration_id=0x040, data=bytes(8), is_extended_id=False)
    assert classify_error_frame(ordinary) is None


def test_a_bus_off_frame_while_enabling_stops_the_enable(make_rig: MakeRig) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    rig.inject(_error_frame(0x040))
    time.sleep(0.01)
    # The frame waits on the bus before enter(), which drains stale frames first...
    exo.enter()
    exo.exit()
    # ...but one arriving during the exchange is a fault.
    original = rig.motors[0].handle_frame

    def bus_off_then_answer(msg: can.Message) -> bool:
        if msg.arbitration_id == 1:
            rig.inject(_error_frame(0x040))
        return original(msg)

    rig.motors[0].handle_frame = bus_off_then_answer  # type: ignore[method-assign]
    enter_fails(exo, BusFault.BUS_OFF)


def test_a_send_failure_is_a_named_fault_never_an_exception(
    make_rig: MakeRig, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()

    def enobufs(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)

    monkeypatch.setattr(rig.bus, "send", enobufs)
    exo.send((1.0, 1.0))  # must not raise: the loop goes on to zero torque
    faults = exo.read().faults
    assert faults and all(f.startswith("send_failed: ") for f in faults)
    assert "ENOBUFS" in faults[0] and "hardware e-stop" in faults[0]
    monkeypatch.undo()
    exo.exit()


def test_send_failure_while_enabling(make_rig: MakeRig, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = make_rig()

    def enobufs(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)

    monkeypatch.setattr(rig.bus, "send", enobufs)
    enter_fails(exo_for(rig), BusFault.SEND_FAILED)


def test_a_motor_that_goes_silent_after_enable(make_rig: MakeRig) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    assert ticks(exo, 10) == []
    rig.server.stop()  # both motors stop answering
    faults = ticks(exo, 70)  # silent for 0.7 s, past the 0.5 s horizon
    silent = [f for f in faults if f.startswith("motor_silent: ")]
    assert len(silent) == 2, faults  # once per side, not once per tick
    rig.server.start()
    exo.exit()


def test_an_error_code_mid_trial(make_rig: MakeRig) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    ticks(exo, 5)
    rig.motors[0].inject_error(MotorError.OVER_TEMPERATURE)
    faults = ticks(exo, 3)
    assert any(f.startswith("motor_error: left motor: over_temperature") for f in faults), faults
    exo.exit()


# --------------------------------------------------------------------------- e-stop


def test_estop_then_clear_drops_queued_frames_and_starts_from_zero(make_rig: MakeRig) -> None:
    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    ticks(exo, 10, torque=3.0)
    assert rig.motors[0].applied_torque_nm == pytest.approx(3.0, abs=0.02)
    exo.estop()
    rig.sent()
    exo.send((3.0, 3.0))  # asked for torque, latched: zero goes out
    assert is_zero(torques_sent(rig.sent()), 2)
    # Stale replies and a fault queued before the clear must not survive it.
    rig.inject(_error_frame(0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0])))
    time.sleep(0.02)
    exo.clear()
    assert not exo.estopped
    sent = rig.sent()
    assert is_zero(torques_sent(sent), 2), "clear sends zero and nothing old"
    reading = exo.read()
    assert reading.faults == []
    # No reply since the clear yet: the old readings are gone, not reported as fresh.
    assert math.isnan(reading.hip_deg[0]) or reading.age_s[0] < 0.02
    time.sleep(0.02)
    assert rig.sent() == [], "nothing is resent after the clear"
    assert is_zero([m.applied_torque_nm for m in rig.motors], 2)
    exo.exit()


def test_estop_from_another_thread_zeroes_the_next_send(make_rig: MakeRig) -> None:
    import threading

    rig = make_rig()
    exo = exo_for(rig)
    exo.enter()
    ticks(exo, 3, torque=2.0)
    t = threading.Thread(target=exo.estop)
    t.start()
    t.join()
    rig.sent()
    ticks(exo, 3, torque=2.0)
    assert is_zero(torques_sent(rig.sent()), 6)
    exo.exit()
