"""The motor port (controller.hardware.motor) and the motor-model tables, on a real
python-can ``virtual`` bus with simulated motors: the exchange's timeout, error-frame
classification and fault mapping are tested here once, for every caller (the
exoskeleton, bring-up); the second model (AK70-10) is a table only, packed, unpacked and
driven through the simulated motor."""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from controller.core.config import ConfigError, load_config
from controller.hardware.ak80_9 import (
    AK80Driver,
    MitCommand,
    MotorError,
    decode_command,
    decode_reply,
    encode_command,
)
from controller.hardware.bus_faults import CAN_ERR_BUSOFF, CAN_ERR_CRTL, BusFault, BusFaultError
from controller.hardware.exo import CanExoskeleton
from controller.hardware.motor import (
    FaultKind,
    Motor,
    MotorBus,
    MotorFault,
    collect_replies,
)
from controller.hardware.motor_models import MOTOR_MODELS, MitLimits, motor_model
from controller.hardware.wiring import ENABLE_WAIT_S, make_motors
from tests.controller._sim_rig import SimRig

AK70 = MOTOR_MODELS["ak70-10"].limits()
SIDES = ("left", "right")
WAIT_S = 0.05


@pytest.fixture
def rig() -> Iterator[SimRig]:
    rig = SimRig()
    yield rig
    rig.close()


def _port(rig: SimRig, limits: MitLimits | None = None, wait_s: float = WAIT_S) -> MotorBus:
    motors = make_motors(rig.bus, (1, 2), limits or MitLimits(), reply_timeout_s=0.005)
    return MotorBus(rig.bus, motors, SIDES, wait_s=wait_s)


def _zero(motor: Motor) -> None:
    motor.send_command(torque_nm=0.0)


# --------------------------------------------------------------------------- the exchange


def test_the_exchange_returns_one_reply_per_motor_in_order(rig: SimRig) -> None:
    port = _port(rig, wait_s=1.0)
    states = port.exchange(_zero, "zero command")
    assert [s.motor_id for s in states] == [1, 2]


def test_a_silent_motor_times_out_after_every_try_naming_its_side() -> None:
    rig = SimRig(per_motor={2: {"servo_mode": True}})
    try:
        port = _port(rig)
        t0 = time.monotonic()
        with pytest.raises(BusFaultError) as info:
            port.exchange(_zero, "zero command", tries=2)
        elapsed = time.monotonic() - t0
    finally:
        rig.close()
    assert info.value.fault is BusFault.MOTOR_SILENT and info.value.side == "right"
    assert "id 2" in str(info.value) and "(2 tries)" in str(info.value)
    assert elapsed >= 2 * WAIT_S


def test_collect_replies_times_out_naming_the_first_missing_motor() -> None:
    rig = SimRig(per_motor={1: {"servo_mode": True}})
    try:
        motors = make_motors(rig.bus, (1, 2), MitLimits(), reply_timeout_s=WAIT_S)
        for motor in motors:
            motor.send_command(torque_nm=0.0)
        with pytest.raises(MotorFault) as info:
            collect_replies(motors)
    finally:
        rig.close()
    assert info.value.kind is FaultKind.TIMEOUT and info.value.motor_id == 1


def _error_frame(cls: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=cls, is_error_frame=True, data=data, is_extended_id=False)


def test_an_error_frame_is_classified_once_and_ends_the_exchange(rig: SimRig) -> None:
    port = _port(rig, wait_s=1.0)
    rig.inject(_error_frame(CAN_ERR_BUSOFF))
    with pytest.raises(BusFaultError) as info:
        port.exchange(_zero, "zero command")
    assert info.value.fault is BusFault.BUS_OFF and port.error_frames == 1


def test_a_non_fatal_error_frame_is_reported_and_the_exchange_goes_on(rig: SimRig) -> None:
    port = _port(rig, wait_s=1.0)
    passive = bytes((0, 0x20, 0, 0, 0, 0, 0, 0))  # tx error-passive
    rig.inject(_error_frame(CAN_ERR_CRTL, passive))
    fatal = frozenset({BusFault.BUS_OFF, BusFault.NO_ACK})
    states = port.exchange(_zero, "zero command", discard=True, fatal=fatal)
    assert len(states) == 2
    assert len(port.bus_errors) == 1 and "controller_passive" in port.bus_errors[0]


# --------------------------------------------------------------------------- fault mapping


def test_an_error_code_maps_to_motor_error_or_is_returned(rig: SimRig) -> None:
    rig.motors[0].inject_error(MotorError.UNDER_VOLTAGE)
    port = _port(rig, wait_s=1.0)
    with pytest.raises(BusFaultError) as info:
        port.exchange(_zero, "zero command")
    assert info.value.fault is BusFault.MOTOR_ERROR and info.value.side == "left"
    assert "under_voltage" in str(info.value)
    (state,) = port.exchange(_zero, "zero command", only=[0], error_codes_are_faults=False)
    assert state.error_code == MotorError.UNDER_VOLTAGE


def test_a_malformed_reply_maps_to_malformed_frame(rig: SimRig) -> None:
    port = _port(rig, wait_s=1.0)
    rig.inject(can.Message(arbitration_id=1, data=bytes(4), is_extended_id=False))
    with pytest.raises(BusFaultError) as info:
        port.exchange(_zero, "zero command", only=[0])
    assert info.value.fault is BusFault.MALFORMED_FRAME and info.value.side == "left"


class _RefusingBus(can.BusABC):
    """A bus whose sends fail with ``error``; nothing is ever received."""

    def __init__(self, error: Exception) -> None:
        self.error = error
        super().__init__(channel="refusing")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise self.error

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


@pytest.mark.parametrize(
    ("error", "fault", "needle"),
    [
        (
            can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS),
            BusFault.SEND_FAILED,
            "ENOBUFS",
        ),
        (BrokenPipeError(errno.EPIPE, "Broken pipe"), BusFault.BUS_LOST, "EPIPE"),
    ],
)
def test_a_failed_send_maps_to_send_failed_or_bus_lost(
    error: Exception, fault: BusFault, needle: str
) -> None:
    bus = _RefusingBus(error)
    try:
        motors = make_motors(bus, (1, 2), MitLimits(), reply_timeout_s=0.005)
        port = MotorBus(bus, motors, SIDES, wait_s=WAIT_S)
        with pytest.raises(BusFaultError) as info:
            port.exchange(_zero, "zero command")
    finally:
        bus.shutdown()
    assert info.value.fault is fault and needle in str(info.value)
    assert (port.bus_lost is not None) == (fault is BusFault.BUS_LOST)


# --------------------------------------------------------------------------- model tables


def test_the_ak70_10_table_packs_and_unpacks_with_its_own_ranges() -> None:
    assert (AK70.position_max_rad, AK70.velocity_max_rad_s, AK70.torque_max_nm) == (
        12.5,
        50.0,
        25.0,
    )
    assert (AK70.kp_max_nm_per_rad, AK70.kd_max_nm_s_per_rad, AK70.gear_ratio) == (
        500.0,
        5.0,
        10.0,
    )
    command = MitCommand(
        position_rad=-3.0, velocity_rad_s=40.0, kp_nm_per_rad=120.0, torque_nm=24.0
    )
    decoded = decode_command(encode_command(command, AK70), AK70)
    assert decoded.torque_nm == pytest.approx(24.0, abs=AK70.torque_step_nm / 2)
    assert decoded.position_rad == pytest.approx(-3.0, abs=AK70.position_step_rad / 2)
    assert decoded.kp_nm_per_rad == pytest.approx(120.0, abs=AK70.kp_step_nm_per_rad / 2)
    # Read with the AK80-9's ranges, the same frame is another torque: the table matters.
    ak80 = decode_command(encode_command(command, AK70), MitLimits())
    assert ak80.torque_nm == pytest.approx(24.0 * 18.0 / 25.0, abs=0.02)
    # An AK80-9 clamps what the AK70-10 carries.
    clamped = decode_command(encode_command(command, MitLimits()), MitLimits())
    assert clamped.torque_nm == pytest.approx(18.0)


def test_the_simulated_motor_runs_as_an_ak70_10_with_its_table() -> None:
    rig = SimRig(motor_ids=(1,), limits=AK70)
    try:
        motor = AK80Driver(rig.bus, 1, AK70, reply_timeout_s=1.0)
        motor.enter_motor_mode()
        state = motor.command(torque_nm=22.0)
        # Beyond the AK80-9's 18 N·m: the simulated AK70-10 applies it and reports it.
        assert rig.motors[0].applied_torque_nm == pytest.approx(22.0, abs=AK70.torque_step_nm)
        assert state.torque_nm == pytest.approx(22.0, abs=AK70.torque_step_nm)
        assert decode_reply(bytes(8), AK70).torque_nm == pytest.approx(-25.0)
        rig.motors[0].power_cycle(0.001, rotor_turns=1)
        time.sleep(0.01)
        after = motor.command(torque_nm=0.0)
        before = rig.motors[0].joint_position_rad
        # One rotor turn behind a 10:1 gear is 36 deg of output.
        assert math.degrees(abs(after.position_rad - before)) == pytest.approx(36.0, abs=1.0)
    finally:
        rig.close()


def test_config_selects_the_model_and_derives_its_errors_from_the_table(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[motors]\nmodel = "ak70-10"\n')
    motors = load_config(path).motors
    assert motors.limits() == AK70 and motors.gear() == 10.0
    path.write_text('[motors]\nmodel = "ak99-1"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert f"accepted: {', '.join(sorted(MOTOR_MODELS))}" in str(info.value)
    path.write_text('[motors]\nmodel = "ak70-10"\ngear_ratio = 9.0\n')
    with pytest.raises(ConfigError, match="not the ak70-10's 10.0:1"):
        load_config(path)
    with pytest.raises(KeyError, match="accepted: ak70-10, ak80-9"):
        motor_model("ak99-1")


def test_the_exoskeleton_drives_ak70_10_motors_from_config(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[motors]\nmodel = "ak70-10"\n')
    cfg = load_config(path)
    rig = SimRig(limits=AK70)
    try:
        exo = CanExoskeleton.from_config(rig.bus, cfg, check_standing=False)
        assert exo.port.wait_s == max(ENABLE_WAIT_S, cfg.motors.reply_timeout_s)
        exo.enter()
        try:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                exo.read()
                exo.send((20.0, -20.0))  # every tick, as the loop does (the motors' watchdog)
                time.sleep(0.005)
                torques = [m.applied_torque_nm for m in rig.motors]
                if abs(torques[0] - 20.0) < 0.1 and abs(torques[1] + 20.0) < 0.1:
                    break
            assert torques == pytest.approx([20.0, -20.0], abs=0.1)
        finally:
            exo.exit()
    finally:
        rig.close()


def test_the_simulated_device_takes_the_model_table_the_controller_uses() -> None:
    from controller.sim.device import DeviceSpec

    spec = DeviceSpec("hemiplegic", 3, "LG", 1.0, 60.0, motor_limits=AK70)
    assert spec.motor_limits.torque_max_nm == 25.0 and spec.gear_ratio == 10.0
    assert DeviceSpec("hemiplegic", 3, "LG", 1.0, 60.0).motor_limits == MitLimits()
