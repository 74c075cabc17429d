"""AK80-9 MIT-mode codec, driver and simulated motor, on python-can's virtual bus.

Two ``can.Bus(interface="virtual")`` objects on the same channel deliver frames to each
other, so a driver on one and a simulated motor on the other talk as they would across a
real CAN bus. Each test gets its own channel, and every bus it opens must be shut down.
"""

from __future__ import annotations

import itertools
import math
import pickle
import random
import threading
import time
from collections.abc import Callable, Iterator

import can
import pytest

from controller.hardware.ak80_9 import (
    AK80Driver,
    FrameError,
    MitCommand,
    MotorError,
    SpecialCommand,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
    fault_kind_for_error_code,
    float_to_uint,
    parse_special,
    uint_to_float,
)
from controller.hardware.motor import (
    FaultKind,
    MotorFault,
    MotorState,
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
from controller.sim.sim_motor import SimulatedAK80, SimulatedMotorBus, WatchdogTimeout

LIMITS = MitLimits()
MOTOR_ID = 1
# Many exchanges per test must fit the < 5 s budget; a missing reply is waited for 20 ms.
SHORT_TIMEOUT_S = 0.02
# With a background simulated motor, thread scheduling on a loaded 2-core machine can
# delay a reply by far more than a real motor would; this is not what the tests measure.
THREADED_TIMEOUT_S = 1.0

BusFactory = Callable[[], can.BusABC]


# --------------------------------------------------------------------------- fixtures


_channel_numbers = itertools.count()


@pytest.fixture
def new_bus(request: pytest.FixtureRequest) -> Iterator[BusFactory]:
    """Opens virtual buses on one channel unique to the test; shuts them down after."""
    channel = f"{request.node.nodeid}#{next(_channel_numbers)}"
    buses: list[can.BusABC] = []

    def make() -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=channel)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


class FakeClock:
    """Injectable clock for the simulated motor: time moves only when a test says so."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def host_bus(new_bus: BusFactory) -> can.BusABC:
    return new_bus()


@pytest.fixture
def motor_bus(new_bus: BusFactory, host_bus: can.BusABC) -> can.BusABC:
    # Depends on host_bus so both are on the test's channel (and opened in this order).
    return new_bus()


@pytest.fixture
def sim(motor_bus: can.BusABC, clock: FakeClock) -> SimulatedAK80:
    return SimulatedAK80(motor_bus, MOTOR_ID, clock=clock)


@pytest.fixture
def driver(host_bus: can.BusABC) -> AK80Driver:
    return AK80Driver(host_bus, MOTOR_ID, reply_timeout_s=SHORT_TIMEOUT_S)


def exchange(driver: AK80Driver, sim: SimulatedAK80, **command: float) -> MotorState:
    """One deterministic command/reply: send, let the motor step, read the reply."""
    driver.send_command(**command)
    assert sim.process_pending() == 1
    return driver.poll_reply()


def enter(driver: AK80Driver, sim: SimulatedAK80) -> None:
    driver.send_special(SpecialCommand.ENTER_MOTOR_MODE)
    sim.process_pending()
    driver.poll_reply()
    assert sim.in_motor_mode


def reply_frame(data: bytes | list[int], arbitration_id: int = 0) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


# --------------------------------------------------------------------------- codec

FIELDS = {
    # name: (min, max, bits, step)
    "position_rad": (-12.5, 12.5, POSITION_BITS, LIMITS.position_step_rad),
    "velocity_rad_s": (-50.0, 50.0, VELOCITY_BITS, LIMITS.velocity_step_rad_s),
    "kp_nm_per_rad": (0.0, 500.0, KP_BITS, LIMITS.kp_step_nm_per_rad),
    "kd_nm_s_per_rad": (0.0, 5.0, KD_BITS, LIMITS.kd_step_nm_s_per_rad),
    "torque_nm": (-18.0, 18.0, TORQUE_BITS, LIMITS.torque_step_nm),
}


def test_default_limits_are_the_documented_ak80_9_values() -> None:
    assert (LIMITS.position_max_rad, LIMITS.velocity_max_rad_s, LIMITS.torque_max_nm) == (
        12.5,
        50.0,
        18.0,
    )
    assert (LIMITS.kp_max_nm_per_rad, LIMITS.kd_max_nm_s_per_rad, LIMITS.gear_ratio) == (
        500.0,
        5.0,
        9.0,
    )
    assert LIMITS.torque_step_nm == pytest.approx(36.0 / 4095)


@pytest.mark.parametrize("field", ["torque_max_nm", "kp_max_nm_per_rad", "gear_ratio"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_limits_reject_non_positive_or_non_finite(field: str, bad: float) -> None:
    with pytest.raises(ValueError, match=field):
        MitLimits(**{field: bad})


@pytest.mark.parametrize("bits", [12, 16])
def test_scalar_map_endpoints_are_exact(bits: int) -> None:
    top = (1 << bits) - 1
    assert float_to_uint(-18.0, -18.0, 18.0, bits) == 0
    assert float_to_uint(18.0, -18.0, 18.0, bits) == top
    assert uint_to_float(0, -18.0, 18.0, bits) == -18.0
    assert uint_to_float(top, -18.0, 18.0, bits) == 18.0
    with pytest.raises(ValueError):
        uint_to_float(top + 1, -18.0, 18.0, bits)


def test_command_round_trip_over_the_full_ranges() -> None:
    rng = random.Random(20240604)
    samples: list[dict[str, float]] = [
        {name: lo for name, (lo, _, _, _) in FIELDS.items()},
        {name: hi for name, (_, hi, _, _) in FIELDS.items()},
    ]
    samples[1]["torque_nm"] = 17.0  # all maxima at once would pack to a special frame
    samples += [
        {name: rng.uniform(lo, hi) for name, (lo, hi, _, _) in FIELDS.items()} for _ in range(3000)
    ]
    for values in samples:
        command = MitCommand(**values)
        decoded = decode_command(encode_command(command, LIMITS), LIMITS)
        for name, (_, _, _, step) in FIELDS.items():
            error = abs(getattr(decoded, name) - values[name])
            assert error <= step, (name, values[name], error, step)


def test_endpoints_of_each_field_decode_exactly() -> None:
    for name, (lo, hi, _, _) in FIELDS.items():
        for value in (lo, hi):
            decoded = decode_command(encode_command(MitCommand(**{name: value}), LIMITS), LIMITS)
            assert getattr(decoded, name) == value, name


def test_reply_round_trip_over_the_full_ranges() -> None:
    rng = random.Random(7)
    for i in range(3000):
        state = MotorState(
            motor_id=rng.randint(1, 255),
            position_rad=rng.uniform(-12.5, 12.5) if i else -12.5,
            velocity_rad_s=rng.uniform(-50.0, 50.0) if i else 50.0,
            torque_nm=rng.uniform(-18.0, 18.0) if i else -18.0,
            temperature_c=float(rng.randint(-40, 215)),
            error_code=rng.randint(0, 7),
        )
        decoded = decode_reply(encode_reply(state, LIMITS), LIMITS, timestamp_s=1.5)
        assert decoded.motor_id == state.motor_id
        assert abs(decoded.position_rad - state.position_rad) <= LIMITS.position_step_rad
        assert abs(decoded.velocity_rad_s - state.velocity_rad_s) <= LIMITS.velocity_step_rad_s
        assert abs(decoded.torque_nm - state.torque_nm) <= LIMITS.torque_step_nm
        assert decoded.temperature_c == state.temperature_c
        assert decoded.error_code == state.error_code
        assert decoded.timestamp_s == 1.5


def test_command_bit_layout() -> None:
    # Pick values that land on known raw integers, then check every nibble's place.
    raw = {"position_rad": 0x1234, "velocity_rad_s": 0x567, "kp_nm_per_rad": 0x89A}
    raw |= {"kd_nm_s_per_rad": 0xBCD, "torque_nm": 0xEF0}
    values = {
        name: uint_to_float(raw[name], lo, hi, bits) for name, (lo, hi, bits, _) in FIELDS.items()
    }
    data = encode_command(MitCommand(**values), LIMITS)
    assert data == bytes.fromhex("12 34 56 78 9A BC DE F0")


def test_reply_bit_layout_and_temperature_offset() -> None:
    data = bytes.fromhex("01 12 34 56 78 9A 50 03")
    state = decode_reply(data, LIMITS)
    assert state.motor_id == 1
    assert state.position_rad == uint_to_float(0x1234, -12.5, 12.5, 16)
    assert state.velocity_rad_s == uint_to_float(0x567, -50.0, 50.0, 12)
    assert state.torque_nm == uint_to_float(0x89A, -18.0, 18.0, 12)
    assert state.temperature_c == 0x50 - 40
    assert state.error_code == 3
    assert encode_reply(state, LIMITS) == data
    unoffset = decode_reply(data, MitLimits(temperature_offset_c=0.0))
    assert unoffset.temperature_c == 0x50


def test_out_of_range_values_are_clamped() -> None:
    command = MitCommand(
        position_rad=100.0,
        velocity_rad_s=-1e9,
        kp_nm_per_rad=-3.0,
        kd_nm_s_per_rad=50.0,
        torque_nm=-22.0,
    )
    decoded = decode_command(encode_command(command, LIMITS), LIMITS)
    assert decoded == MitCommand(
        position_rad=12.5,
        velocity_rad_s=-50.0,
        kp_nm_per_rad=0.0,
        kd_nm_s_per_rad=5.0,
        torque_nm=-18.0,
    )
    hot = MotorState(1, 0.0, 0.0, 99.0, temperature_c=400.0)
    decoded_state = decode_reply(encode_reply(hot, LIMITS), LIMITS)
    assert decoded_state.torque_nm == 18.0
    assert decoded_state.temperature_c == 215.0


@pytest.mark.parametrize("field", list(FIELDS))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_is_rejected(field: str, bad: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        encode_command(MitCommand(**{field: bad}), LIMITS)


def test_non_finite_state_is_rejected() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        encode_reply(MotorState(1, math.nan, 0.0, 0.0, 20.0), LIMITS)


def test_special_frames_are_exact() -> None:
    assert SpecialCommand.ENTER_MOTOR_MODE.frame == bytes.fromhex("FF FF FF FF FF FF FF FC")
    assert SpecialCommand.EXIT_MOTOR_MODE.frame == bytes.fromhex("FF FF FF FF FF FF FF FD")
    assert SpecialCommand.SET_ZERO.frame == bytes.fromhex("FF FF FF FF FF FF FF FE")
    for special in SpecialCommand:
        assert parse_special(bytearray(special.frame)) is special
    assert parse_special(encode_command(MitCommand(), LIMITS)) is None


def test_a_set_point_that_packs_to_a_special_frame_is_refused() -> None:
    everything_max = MitCommand(12.5, 50.0, 500.0, 5.0, torque_nm=18.0 - LIMITS.torque_step_nm)
    with pytest.raises(ValueError, match="special frame"):
        encode_command(everything_max, LIMITS)


@pytest.mark.parametrize("length", [0, 7, 9])
def test_wrong_length_frames_do_not_decode(length: int) -> None:
    with pytest.raises(FrameError):
        decode_reply(bytes(length), LIMITS)
    with pytest.raises(FrameError):
        decode_command(bytes(length), LIMITS)


def test_error_codes_map_to_fault_kinds() -> None:
    assert fault_kind_for_error_code(0) is None
    expected = [
        "over_temperature",
        "over_current",
        "over_voltage",
        "under_voltage",
        "encoder_fault",
        "mosfet_over_temperature",
        "motor_lock_up",
    ]
    assert [fault_kind_for_error_code(code) for code in range(1, 8)] == expected
    assert fault_kind_for_error_code(200) == "unknown_error"


def test_motor_fault_survives_pickling() -> None:
    state = MotorState(2, 0.1, 0.0, 0.0, 60.0, error_code=1)
    fault = pickle.loads(
        pickle.dumps(MotorFault("over_temperature", "hot", motor_id=2, state=state))
    )
    assert (fault.kind, fault.motor_id, fault.state, fault.error_code) == (
        FaultKind.OVER_TEMPERATURE,
        2,
        state,
        1,
    )
    assert str(fault) == "motor 2: over_temperature: hot"


# --------------------------------------------------------------------------- driver + sim


def test_driver_and_sim_round_trip(driver: AK80Driver, sim: SimulatedAK80) -> None:
    sim.set_joint_state(position_rad=0.4, velocity_rad_s=-1.5)
    sim.temperature_c = 41.0
    enter(driver, sim)
    state = exchange(driver, sim, torque_nm=3.0)
    assert state.motor_id == MOTOR_ID
    assert abs(state.torque_nm - 3.0) <= LIMITS.torque_step_nm
    assert abs(sim.applied_torque_nm - 3.0) <= LIMITS.torque_step_nm / 2
    assert abs(state.position_rad - 0.4) <= LIMITS.position_step_rad
    assert abs(state.velocity_rad_s + 1.5) <= LIMITS.velocity_step_rad_s
    assert state.temperature_c == 41.0
    assert state.error_code == 0
    assert driver.last_state == state


def test_sim_applies_the_mit_law_and_clamps(driver: AK80Driver, sim: SimulatedAK80) -> None:
    enter(driver, sim)
    sim.set_joint_state(position_rad=0.3, velocity_rad_s=0.2)
    exchange(
        driver,
        sim,
        position_rad=0.5,
        velocity_rad_s=0.0,
        kp_nm_per_rad=20.0,
        kd_nm_s_per_rad=1.0,
        torque_nm=1.0,
    )
    # 20 * (0.5 - 0.3) + 1 * (0 - 0.2) + 1 = 4.8 N·m, up to the command's quantization.
    assert sim.applied_torque_nm == pytest.approx(4.8, abs=0.02)
    # The law runs continuously on the latest joint state, like the motor's current loop.
    sim.set_joint_state(position_rad=0.5, velocity_rad_s=0.0)
    assert sim.applied_torque_nm == pytest.approx(1.0, abs=0.02)
    sim.set_joint_state(position_rad=-3.0, velocity_rad_s=0.0)
    assert sim.applied_torque_nm == 18.0


def test_sim_gives_no_torque_outside_motor_mode(driver: AK80Driver, sim: SimulatedAK80) -> None:
    state = exchange(driver, sim, torque_nm=5.0)  # the firmware answers but ignores it
    assert sim.applied_torque_nm == 0.0
    assert abs(state.torque_nm) <= LIMITS.torque_step_nm


def test_set_zero_moves_the_reported_origin(driver: AK80Driver, sim: SimulatedAK80) -> None:
    sim.set_joint_state(position_rad=1.2, velocity_rad_s=0.0)
    driver.send_special(SpecialCommand.SET_ZERO)
    sim.process_pending()
    assert abs(driver.poll_reply().position_rad) <= LIMITS.position_step_rad
    sim.set_joint_state(position_rad=1.5, velocity_rad_s=0.0)
    assert abs(exchange(driver, sim).position_rad - 0.3) <= LIMITS.position_step_rad


def test_blocking_api_and_context_manager_against_a_running_sim(
    host_bus: can.BusABC, sim: SimulatedAK80
) -> None:
    driver = AK80Driver(host_bus, MOTOR_ID, reply_timeout_s=THREADED_TIMEOUT_S)
    sim.set_joint_state(position_rad=0.25, velocity_rad_s=0.0)
    with sim, driver:
        assert sim.in_motor_mode and driver.in_motor_mode
        state = driver.command(torque_nm=-2.0)
        assert abs(state.torque_nm + 2.0) <= LIMITS.torque_step_nm
        assert abs(driver.set_zero().position_rad) <= LIMITS.position_step_rad
    assert not sim.in_motor_mode and not driver.in_motor_mode
    assert sim.applied_torque_nm == 0.0
    assert sim.frames_handled == 5  # enter, command, zero, zero torque, exit


def test_context_manager_exit_zeroes_torque_then_leaves_and_reports_faults(
    driver: AK80Driver, motor_bus: can.BusABC
) -> None:
    # Nobody answers: with no exception in flight, the shutdown fault is raised...
    with pytest.raises(MotorFault, match="timeout"):
        driver.__exit__(None, None, None)
    sent = [motor_bus.recv(timeout=0.0) for _ in range(2)]
    assert [bytes(f.data) for f in sent if f is not None] == [
        encode_command(MitCommand(), LIMITS),
        SpecialCommand.EXIT_MOTOR_MODE.frame,
    ]
    # ...but it never masks the exception that ended the block.
    with pytest.raises(RuntimeError, match="boom"):
        try:
            raise RuntimeError("boom")
        except RuntimeError as error:
            driver.__exit__(type(error), error, None)
            raise
    assert not driver.in_motor_mode


def test_failed_entry_raises_and_asks_the_motor_to_leave_motor_mode(
    driver: AK80Driver, motor_bus: can.BusABC
) -> None:
    with pytest.raises(MotorFault) as caught, driver:
        pytest.fail("the block must not run without the motor's reply")
    assert caught.value.kind == "timeout"
    frames = [motor_bus.recv(timeout=0.0) for _ in range(2)]
    assert [bytes(f.data) for f in frames if f is not None] == [
        SpecialCommand.ENTER_MOTOR_MODE.frame,
        SpecialCommand.EXIT_MOTOR_MODE.frame,
    ]


@pytest.mark.parametrize("code", [*range(1, 8), 42])
def test_error_codes_become_motor_faults(driver: AK80Driver, sim: SimulatedAK80, code: int) -> None:
    enter(driver, sim)
    exchange(driver, sim, torque_nm=4.0)
    sim.set_joint_state(position_rad=0.7, velocity_rad_s=0.0)
    sim.inject_error(code)
    assert sim.applied_torque_nm == 0.0  # the simulated driver cuts its output on a fault
    with pytest.raises(MotorFault) as caught:
        exchange(driver, sim, torque_nm=4.0)
    fault = caught.value
    expected = FaultKind.UNKNOWN_ERROR if code == 42 else fault_kind_for_error_code(code)
    assert fault.kind == expected
    assert fault.motor_id == MOTOR_ID and fault.error_code == code
    assert fault.state is not None
    assert abs(fault.state.position_rad - 0.7) <= LIMITS.position_step_rad
    sim.clear_error()
    assert exchange(driver, sim, torque_nm=4.0).error_code == MotorError.NONE


def test_missing_reply_is_a_timeout_fault(driver: AK80Driver) -> None:
    started = time.monotonic()
    with pytest.raises(MotorFault) as caught:
        driver.command(torque_nm=1.0)
    assert caught.value.kind == "timeout"
    assert caught.value.motor_id == MOTOR_ID
    assert time.monotonic() - started >= SHORT_TIMEOUT_S


def test_frames_from_other_ids_are_ignored_while_waiting(
    driver: AK80Driver, motor_bus: can.BusABC
) -> None:
    rng = random.Random(3)
    good = encode_reply(MotorState(MOTOR_ID, 0.5, 0.0, 2.0, 30.0), LIMITS)
    for _ in range(50):
        other_id = rng.choice([2, 3, 0x7F, 0x141])
        payload = bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))
        motor_bus.send(reply_frame(payload, arbitration_id=other_id))
        # Another motor's well-formed reply on the shared host id.
        motor_bus.send(reply_frame(bytes([2]) + good[1:], arbitration_id=0))
    motor_bus.send(can.Message(arbitration_id=MOTOR_ID, data=good, is_extended_id=True))
    motor_bus.send(can.Message(is_error_frame=True))
    motor_bus.send(reply_frame(good))
    state = driver.poll_reply()
    assert state.motor_id == MOTOR_ID and abs(state.position_rad - 0.5) <= 1e-3
    assert driver.ignored_frames == 102


@pytest.mark.parametrize("length", [0, 4, 7])
@pytest.mark.parametrize("arbitration_id", [0, MOTOR_ID])
def test_wrong_length_reply_is_malformed(
    driver: AK80Driver, motor_bus: can.BusABC, length: int, arbitration_id: int
) -> None:
    motor_bus.send(reply_frame(bytes([MOTOR_ID] + [0] * (length - 1))[:length], arbitration_id))
    with pytest.raises(MotorFault) as caught:
        driver.poll_reply()
    assert caught.value.kind == "malformed_frame"


def test_wrong_id_in_byte_0_is_malformed(driver: AK80Driver, motor_bus: can.BusABC) -> None:
    data = encode_reply(MotorState(5, 0.0, 0.0, 0.0, 30.0), LIMITS)
    motor_bus.send(reply_frame(data, arbitration_id=MOTOR_ID))
    with pytest.raises(MotorFault) as caught:
        driver.poll_reply()
    assert caught.value.kind == "malformed_frame"


def test_a_late_reply_is_not_taken_for_the_next_one(
    driver: AK80Driver, motor_bus: can.BusABC
) -> None:
    stale = encode_reply(MotorState(MOTOR_ID, -1.0, 0.0, 0.0, 30.0), LIMITS)
    motor_bus.send(reply_frame(stale))
    motor_bus.send(reply_frame(stale))
    assert discard_stale_frames(driver.bus) == 2
    with pytest.raises(MotorFault, match="timeout"):
        driver.poll_reply()


def test_send_both_then_read_both_on_a_shared_bus(new_bus: BusFactory, clock: FakeClock) -> None:
    host = new_bus()
    motors_side = new_bus()
    left, right = (SimulatedAK80(motors_side, i, clock=clock) for i in (1, 2))
    served = SimulatedMotorBus(motors_side, [left, right])
    drivers = [AK80Driver(host, i, reply_timeout_s=SHORT_TIMEOUT_S) for i in (1, 2)]
    left.set_joint_state(0.1, 0.0)
    right.set_joint_state(-0.2, 0.0)
    for d in drivers:
        d.send_special(SpecialCommand.ENTER_MOTOR_MODE)
    served.process_pending()
    collect_replies(drivers)

    discard_stale_frames(host)
    drivers[0].send_command(torque_nm=2.0)
    drivers[1].send_command(torque_nm=-6.0)
    assert served.process_pending() == 2
    states = collect_replies(drivers)
    assert abs(states[1].torque_nm - 2.0) <= LIMITS.torque_step_nm
    assert abs(states[2].torque_nm + 6.0) <= LIMITS.torque_step_nm
    assert abs(states[2].position_rad + 0.2) <= LIMITS.position_step_rad
    assert (left.applied_torque_nm, right.applied_torque_nm) == pytest.approx((2.0, -6.0), abs=0.01)

    # Only one motor answers: the fault names the silent one.
    drivers[0].send_command()
    drivers[1].send_command()
    left.handle_frame(motors_side.recv(timeout=0.0) or pytest.fail("no frame"))
    with pytest.raises(MotorFault) as caught:
        collect_replies(drivers)
    assert (caught.value.kind, caught.value.motor_id) == ("timeout", 2)


def test_sim_drops_malformed_frames_and_frames_for_others(
    host_bus: can.BusABC, sim: SimulatedAK80
) -> None:
    host_bus.send(reply_frame(bytes(4), arbitration_id=MOTOR_ID))
    host_bus.send(reply_frame(bytes(8), arbitration_id=MOTOR_ID + 1))
    assert sim.process_pending() == 1
    assert sim.malformed_frames == 1 and sim.frames_handled == 0
    assert host_bus.recv(timeout=0.0) is None  # no reply to either


# --------------------------------------------------------------------------- watchdog


def test_watchdog_drops_torque_after_50_ms_and_not_before(
    driver: AK80Driver, sim: SimulatedAK80, clock: FakeClock
) -> None:
    enter(driver, sim)
    exchange(driver, sim, torque_nm=5.0)
    commanded_at_s = clock.now_s
    for elapsed_s in (0.010, 0.049, 0.050):
        clock.now_s = commanded_at_s + elapsed_s
        assert not sim.check_watchdog()
        assert sim.applied_torque_nm == pytest.approx(5.0, abs=0.01)
    assert sim.timeout_events == []

    clock.now_s = commanded_at_s + 0.0501
    assert sim.applied_torque_nm == 0.0  # reading the output evaluates the watchdog
    (event,) = sim.timeout_events
    assert event.time_s == clock.now_s
    assert event.since_last_command_s == pytest.approx(0.0501)
    clock.now_s += 1.0
    assert not sim.check_watchdog()  # one event per silence
    assert len(sim.timeout_events) == 1

    # The next command re-arms it; the reply already shows the restored torque.
    state = exchange(driver, sim, torque_nm=5.0)
    assert abs(state.torque_nm - 5.0) <= LIMITS.torque_step_nm
    assert sim.applied_torque_nm == pytest.approx(5.0, abs=0.01)


def test_watchdog_counts_from_entering_motor_mode_and_sleeps_outside_it(
    driver: AK80Driver, sim: SimulatedAK80, clock: FakeClock
) -> None:
    clock.now_s += 10.0
    assert not sim.check_watchdog()  # not in motor mode: nothing to guard
    enter(driver, sim)
    entered_at_s = clock.now_s
    assert not sim.check_watchdog(now_s=entered_at_s + 0.050)
    assert sim.check_watchdog(now_s=entered_at_s + 0.051)
    clock.now_s = entered_at_s + 0.3
    exchange(driver, sim, torque_nm=1.0)  # same silence: no second event
    # A silence nobody checked is still recorded when the next command arrives.
    clock.now_s += 0.2
    state = exchange(driver, sim, torque_nm=1.0)
    assert abs(state.torque_nm - 1.0) <= LIMITS.torque_step_nm
    assert [round(e.since_last_command_s, 3) for e in sim.timeout_events] == [0.051, 0.2]
    # Leaving motor mode disarms it.
    driver.send_special(SpecialCommand.EXIT_MOTOR_MODE)
    sim.process_pending()
    driver.poll_reply()
    assert not sim.check_watchdog(now_s=clock.now_s + 5.0)


def test_configurable_watchdog_timeout(
    driver: AK80Driver, motor_bus: can.BusABC, clock: FakeClock
) -> None:
    sim = SimulatedAK80(motor_bus, MOTOR_ID, clock=clock, watchdog_timeout_s=0.2)
    enter(driver, sim)
    exchange(driver, sim, torque_nm=2.0)
    assert not sim.check_watchdog(clock.now_s + 0.15)
    assert sim.check_watchdog(clock.now_s + 0.25)


def test_watchdog_in_real_time_with_a_running_sim(
    host_bus: can.BusABC, motor_bus: can.BusABC
) -> None:
    sim = SimulatedAK80(motor_bus, MOTOR_ID)  # real monotonic clock, background thread
    driver = AK80Driver(host_bus, MOTOR_ID, reply_timeout_s=THREADED_TIMEOUT_S)
    with sim:
        driver.enter_motor_mode()
        state = driver.command(torque_nm=4.0)
        commanded_at_s = time.monotonic()
        assert abs(state.torque_nm - 4.0) <= LIMITS.torque_step_nm

        def trips_after_the_command() -> list[WatchdogTimeout]:
            return [e for e in sim.timeout_events if e.time_s > commanded_at_s]

        deadline_s = commanded_at_s + 2.0
        while not trips_after_the_command() and time.monotonic() < deadline_s:
            time.sleep(0.005)
        (event,) = trips_after_the_command()
        # Generous bounds: the thread polls every millisecond but may be descheduled.
        assert 0.050 < event.since_last_command_s < 1.0
        assert sim.applied_torque_nm == 0.0
        driver.exit_motor_mode()
    assert not any(t.name.startswith("sim-ak80") for t in threading.enumerate())
