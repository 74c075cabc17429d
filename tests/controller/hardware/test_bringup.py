"""Bring-up: opening the bus, hw check, zeroing and the direction check, on python-can's
``virtual`` bus with simulated motors, and ``hipexo sim-device`` / ``hipexo hw check`` as a
lab runs them."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from controller.core.config import REPO_ROOT, CanConfig, Config, MotorsConfig
from controller.hardware.ak80_9 import MotorError, decode_command, parse_special
from controller.hardware.bringup import (
    BringUpError,
    Check,
    direction_check,
    hw_check,
    open_bus,
    zero_encoders,
)
from controller.hardware.bus_faults import BusFault, BusFaultError
from controller.hardware.exo import CanExoskeleton
from controller.hardware.motor_models import MitLimits
from tests.controller._sim_rig import SimRig

MakeRig = Callable[..., SimRig]
LIMITS = MitLimits()


@pytest.fixture
def make_rig() -> Iterator[MakeRig]:
    rigs: list[SimRig] = []

    def make(*args: object, **kwargs: object) -> SimRig:
        rigs.append(SimRig(*args, **kwargs))  # type: ignore[arg-type]
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------------- open_bus


def test_a_missing_socketcan_channel_is_named_with_how_to_bring_it_up() -> None:
    if Path("/sys/class/net/can0").exists():
        pytest.skip("this machine has a can0")
    start = time.monotonic()
    with pytest.raises(BringUpError) as info:
        open_bus(CanConfig(interface="socketcan", channel="can0"))
    assert time.monotonic() - start < 10.0
    assert "can0" in str(info.value)
    assert "ip link set can0 up type can bitrate 1000000" in str(info.value)


def test_an_unreachable_socketcand_is_named() -> None:
    port = free_port()
    cfg = CanConfig(interface="socketcand", options={"host": "127.0.0.1", "port": port})
    with pytest.raises(BringUpError, match=f"127.0.0.1:{port} is unreachable"):
        open_bus(cfg, timeout_s=2.0)


def test_open_bus_passes_extra_keywords_to_python_can() -> None:
    bus = open_bus(
        CanConfig(interface="virtual", channel="open-bus", options={"receive_own_messages": True})
    )
    try:
        bus.send(can.Message(arbitration_id=5, data=b"\x01", is_extended_id=False))
        assert bus.recv(timeout=1.0) is not None  # own message back: the keyword arrived
    finally:
        bus.shutdown()


# --------------------------------------------------------------------------- hw_check


def test_hw_check_passes_on_healthy_motors_without_enabling_them(make_rig: MakeRig) -> None:
    rig = make_rig()
    checks = hw_check(Config(), rig.bus)
    assert all(c.ok for c in checks), [c.line() for c in checks if not c.ok]
    names = by_name(checks)
    assert "left motor answers (id 1)" in names and "right motor answers (id 2)" in names
    assert "temperature 30 C" in names["left motor answers (id 1)"].detail
    assert not any(m.in_motor_mode for m in rig.motors)
    assert all(parse_special(bytes(m.data)) is None for m in rig.sent()), "no mode change"


def test_hw_check_names_a_silent_motor(make_rig: MakeRig) -> None:
    rig = make_rig(motor_ids=(1, 5))
    check = by_name(hw_check(Config(), rig.bus))["right motor answers (id 2)"]
    assert not check.ok and "motor_silent" in check.detail and "servo mode" in check.detail


def test_hw_check_fails_an_error_code_and_a_hot_motor(make_rig: MakeRig) -> None:
    rig = make_rig(per_motor={2: {"temperature_c": 95.0}})
    rig.motors[0].inject_error(MotorError.ENCODER_FAULT)
    names = by_name(hw_check(Config(), rig.bus))
    assert not names["left motor error code"].ok
    assert "encoder_fault" in names["left motor error code"].detail
    assert not names["right motor temperature"].ok and names["right motor error code"].ok


def test_hw_check_reports_error_frames(make_rig: MakeRig) -> None:
    rig = make_rig()
    rig.inject(
        can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x10]) + bytes(6))
    )
    time.sleep(0.01)
    check = by_name(hw_check(Config(), rig.bus))["bus errors"]
    assert not check.ok and "controller_passive" in check.detail


# --------------------------------------------------------------------------- zeroing


def test_zeroing_removes_a_power_up_rotor_turn(make_rig: MakeRig) -> None:
    turn = 2 * math.pi / 9
    rig = make_rig(per_motor={2: {"power_up_offset_rad": -turn}})
    cfg = Config()
    assert not by_name(hw_check(cfg, rig.bus))["right hip position"].ok
    left, right = zero_encoders(rig.bus, cfg)
    assert abs(left) < 0.5 and right == pytest.approx(-40.0, abs=0.5)
    assert all(c.ok for c in hw_check(cfg, rig.bus))


def test_zeroing_a_silent_motor_raises(make_rig: MakeRig) -> None:
    rig = make_rig(motor_ids=(1,))
    with pytest.raises(BusFaultError) as info:
        zero_encoders(rig.bus, Config())
    assert info.value.fault is BusFault.MOTOR_SILENT and "id 2" in str(info.value)


# --------------------------------------------------------------------------- direction


def test_direction_check_moves_the_leg_the_commanded_way_and_ends_at_zero(
    make_rig: MakeRig,
) -> None:
    rig = make_rig()
    result = direction_check(rig.bus, Config(), "left", torque_nm=1.5, duration_s=0.4)
    assert result.agrees and result.measured_sign == 1 and result.motion_deg > 0.5
    flexion = direction_check(rig.bus, Config(), "right", torque_nm=-1.5, duration_s=0.4)
    assert flexion.agrees and flexion.measured_sign == -1
    time.sleep(0.05)
    assert not any(m.in_motor_mode for m in rig.motors)
    assert all(m.applied_torque_nm == 0.0 for m in rig.motors)
    commands = [
        decode_command(bytes(m.data), LIMITS).torque_nm
        for m in rig.sent()
        if parse_special(bytes(m.data)) is None
    ]
    assert max(abs(t) for t in commands) <= 1.5 + LIMITS.torque_step_nm
    assert abs(commands[-1]) <= LIMITS.torque_step_nm  # the last command is zero


def test_direction_check_follows_the_configured_direction(make_rig: MakeRig) -> None:
    rig = make_rig()
    cfg = Config(motors=MotorsConfig(direction=(-1.0, 1.0)))
    result = direction_check(rig.bus, cfg, "left", torque_nm=1.0, duration_s=0.4)
    # The motor turned negative (flexion is negative on it), the hip moved with the command.
    assert result.agrees and result.configured_direction == -1.0
    assert rig.motors[0].joint_position_rad < 0.0
    commands = [
        decode_command(bytes(m.data), LIMITS).torque_nm
        for m in rig.sent()
        if m.arbitration_id == 1 and parse_special(bytes(m.data)) is None
    ]
    assert min(commands) == pytest.approx(-1.0, abs=LIMITS.torque_step_nm)


def test_direction_check_reports_an_encoder_counting_against_the_torque(
    make_rig: MakeRig,
) -> None:
    rig = make_rig(per_motor={2: {"encoder_sign": -1.0}})
    result = direction_check(rig.bus, Config(), "right")
    assert not result.agrees and result.measured_sign == -1
    assert "do not run trials" in result.detail


def test_direction_check_reports_a_motor_that_does_not_move(make_rig: MakeRig) -> None:
    rig = make_rig(per_motor={1: {"ignores_enter": True}})
    # It answers commands but never entered motor mode: no reply to the enter frame.
    with pytest.raises(BusFaultError):
        direction_check(rig.bus, Config(), "left")
    time.sleep(0.05)
    assert not rig.motors[0].in_motor_mode


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"torque_nm": 2.5}, "at most 2.0 N·m"),
        ({"torque_nm": 0.0}, "non-zero"),
        ({"duration_s": 0.6}, "[0.1, 0.5] s"),
        ({"duration_s": 1e-300}, "[0.1, 0.5] s"),
        ({"duration_s": 0.05}, "[0.1, 0.5] s"),
        ({"torque_nm": math.nan}, "at most 2.0 N·m"),
    ],
)
def test_direction_check_refuses_a_larger_pulse(
    make_rig: MakeRig, kwargs: dict[str, float], needle: str
) -> None:
    rig = make_rig()
    with pytest.raises(ValueError) as info:
        direction_check(rig.bus, Config(), "left", **kwargs)
    assert needle in str(info.value)
    assert rig.sent() == [], "nothing was sent"


def test_direction_check_names_the_side() -> None:
    with pytest.raises(ValueError, match="'left' or 'right'"):
        direction_check(None, Config(), "middle")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- sim device


@pytest.fixture
def served() -> Iterator[tuple[Config, threading.Event, list[dict[str, object]]]]:
    from controller.sim.device import DeviceSpec, serve_forever

    spec = DeviceSpec("hemiplegic", 3, "LG", 1.0, 60.0, seed=3, chunk_s=20.0)
    shutdown = threading.Event()
    ready: list[dict[str, object]] = []
    events: list[dict[str, object]] = []

    class Sink:
        def __init__(self, into: list[dict[str, object]]) -> None:
            self.into = into

        def put(self, item: dict[str, object], /) -> None:
            self.into.append(item)

    thread = threading.Thread(
        target=serve_forever,
        args=(spec, shutdown, Sink(ready), Sink(events)),
        name="device-under-test",
        daemon=True,
    )
    thread.start()
    deadline = time.monotonic() + 30.0
    while not ready and time.monotonic() < deadline:
        time.sleep(0.01)
    assert ready, "the device did not come up"
    cfg = Config(
        device="can",
        can=CanConfig(
            interface="socketcand",
            options={"host": "127.0.0.1", "port": int(ready[0]["port"])},  # type: ignore[call-overload]
        ),
    )
    yield cfg, shutdown, events
    shutdown.set()
    thread.join(10.0)
    assert not thread.is_alive()


def test_the_served_device_stands_for_bring_up_and_walks_once_enabled(
    served: tuple[Config, threading.Event, list[dict[str, object]]],
) -> None:
    cfg, _shutdown, events = served
    bus = open_bus(cfg.can)
    try:
        assert all(c.ok for c in hw_check(cfg, bus))
        assert direction_check(bus, cfg, "left").agrees
        exo = CanExoskeleton.from_config(bus, cfg)
        exo.enter()
        hips = []
        t0 = time.monotonic()
        for k in range(300):
            while time.monotonic() < t0 + 0.01 * k:
                time.sleep(0.001)
            reading = exo.read()
            assert reading.faults == []
            hips.append(reading.hip_deg)
            exo.send((0.0, 0.0))
        exo.exit()
        walked = np.array(hips[150:])
        assert np.ptp(walked[:, 0]) > 20.0, "the patient walks while the motors are enabled"
        time.sleep(1.5)
        # Standing again after the motors left motor mode: hw check passes as before.
        assert all(c.ok for c in hw_check(cfg, bus))
    finally:
        bus.shutdown()
    kinds = [e["kind"] for e in events]
    assert "walking" in kinds and "standing" in kinds


# --------------------------------------------------------------------------- CLI


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "app.cli", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO_ROOT)}


def test_hw_check_cli_against_sim_device_passes(tmp_path: Path) -> None:
    port = free_port()
    device = subprocess.Popen(
        _cli("sim-device", "--port", str(port)),
        cwd=REPO_ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert device.stdout is not None
        line = device.stdout.readline()
        assert f"127.0.0.1:{port}" in line, line
        lab = (REPO_ROOT / "configs" / "lab.toml").read_text().replace("29536", str(port))
        (tmp_path / "lab.toml").write_text(lab)
        check = subprocess.run(
            _cli("hw", "check", "--config", str(tmp_path / "lab.toml")),
            cwd=REPO_ROOT,
            env=_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert check.returncode == 0, check.stdout + check.stderr
        lines = check.stdout.splitlines()
        assert sum(line.startswith("PASS") for line in lines) >= 10
        assert not any(line.startswith("FAIL") for line in lines)
    finally:
        device.send_signal(signal.SIGTERM)
        out, _ = device.communicate(timeout=10)
    assert device.returncode == 0, out
    assert "stopped after" in out


def test_hw_check_cli_without_can0_fails_fast_naming_it(tmp_path: Path) -> None:
    if Path("/sys/class/net/can0").exists():
        pytest.skip("this machine has a can0")
    cfg = tmp_path / "can0.toml"
    cfg.write_text('device = "can"\n[can]\ninterface = "socketcan"\nchannel = "can0"\n')
    start = time.monotonic()
    check = subprocess.run(
        _cli("hw", "check", "--config", str(cfg)),
        cwd=REPO_ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert time.monotonic() - start < 10.0
    assert check.returncode != 0
    assert "can0" in check.stdout and "ip link set can0 up" in check.stdout


def test_hw_check_refuses_a_wrong_config_key(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[motors]\nleft = 1\n")
    check = subprocess.run(
        _cli("hw", "check", "--config", str(cfg)),
        cwd=REPO_ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 2 and "left" in check.stderr and "left_id" in check.stderr
