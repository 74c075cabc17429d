"""The simulated exoskeleton across a process boundary: socketcand server and device.

The controller side always uses python-can's own ``socketcand`` client interface, so
these tests check the server against the client the controller really runs. Devices run
in a thread (fast, inspectable) except where the process boundary itself is the point.
Time bounds are generous: a loaded 2-core machine schedules threads late, and that is
not what these tests measure.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from multiprocessing.queues import Queue as MpQueue
from multiprocessing.synchronize import Event as MpEvent
from typing import Any

import can
import numpy as np
import pytest

from controller.hardware.ak80_9 import AK80Driver, MitCommand, decode_reply, encode_command
from controller.hardware.motor_models import MitLimits
from controller.sim.device import (
    PHASE_UNKNOWN,
    DeviceSpec,
    FootswitchFrame,
    HeelStrikeFrame,
    TruthFrame,
    decode_heel_strike,
    decode_truth,
    encode_heel_strike,
    encode_truth,
    footswitch_events,
    parse_sensor_frame,
    run_device,
    start_device_process,
    stop_device_process,
)
from controller.sim.sim_motor import SimulatedAK80
from controller.sim.socketcand import (
    SocketcandProtocolError,
    SocketcandServer,
    frame_element,
    parse_send,
)

LIMITS = MitLimits()
#: Waits for something that normally takes milliseconds.
GENEROUS_S = 2.0
#: Replies normally take a fraction of a millisecond; see the module docstring.
REPLY_TIMEOUT_S = 1.0
#: Thread names of everything these modules start; none may outlive a test.
OWN_THREAD_PREFIXES = ("socketcand-", "sim-ak80", "device-under-test")
#: Short, fast strides so a 1.5 s window holds heel strikes of both sides.
SPEC = DeviceSpec(
    population="able-bodied", subject_seed=3, task="LG", speed_mps=1.4, duration_s=5.0, seed=7
)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(autouse=True)
def _every_bus_is_shut_down(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail a test that leaves a python-can bus of this process open."""
    opened: list[can.BusABC] = []
    original_init = can.BusABC.__init__

    def recording_init(self: can.BusABC, *args: object, **kwargs: object) -> None:
        original_init(self, *args, **kwargs)  # type: ignore[arg-type]
        opened.append(self)

    monkeypatch.setattr(can.BusABC, "__init__", recording_init)
    yield
    # Server-side buses close when their connection's thread ends, just after the
    # client hangs up; give that a moment.
    deadline = time.monotonic() + GENEROUS_S
    while any(not bus._is_shutdown for bus in opened) and time.monotonic() < deadline:
        time.sleep(0.01)
    left_open = [bus for bus in opened if not bus._is_shutdown]
    for bus in left_open:
        bus.shutdown()
    assert not left_open, f"buses left open: {left_open}"


@pytest.fixture(autouse=True)
def _no_thread_is_left_running() -> Iterator[None]:
    def own() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name.startswith(OWN_THREAD_PREFIXES)]

    before = set(own())
    yield
    deadline = time.monotonic() + GENEROUS_S
    while (left := [t for t in own() if t not in before]) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not left, f"threads left running: {left}"


@pytest.fixture
def channel() -> str:
    return f"test-socketcand-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def server(channel: str) -> Iterator[SocketcandServer]:
    with SocketcandServer({"can0": channel}) as srv:
        yield srv


@pytest.fixture
def local_bus(channel: str) -> Iterator[can.BusABC]:
    """A node on the server's virtual channel, in this process."""
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


ClientFactory = Callable[..., can.BusABC]


@pytest.fixture
def client() -> Iterator[ClientFactory]:
    """Opens python-can socketcand clients; shuts every one down after the test."""
    opened: list[can.BusABC] = []

    def make(port: int, *, tcp_tune: bool = True, channel: str = "can0") -> can.BusABC:
        bus = can.Bus(
            interface="socketcand",
            host="127.0.0.1",
            port=port,
            channel=channel,
            tcp_tune=tcp_tune,
        )
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


def recv_until(bus: can.BusABC, count: int, timeout_s: float = GENEROUS_S) -> list[can.Message]:
    frames: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < count and (remaining := deadline - time.monotonic()) > 0.0:
        msg = bus.recv(timeout=remaining)
        if msg is not None:
            frames.append(msg)
    return frames


def wait_for(predicate: Callable[[], bool], timeout_s: float = GENEROUS_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def std(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


# --------------------------------------------------------------------------- protocol


def test_frame_elements_match_what_the_client_parses() -> None:
    msg = can.Message(arbitration_id=0x12, data=b"\x01\xab", is_extended_id=False, timestamp=1.5)
    assert frame_element(msg) == "< frame 012 1.500000 01AB >"
    empty = can.Message(arbitration_id=0x1ABCDEF, data=b"", is_extended_id=True, timestamp=2.0)
    # DLC 0 leaves two spaces, which is what the client's split(" ", 3) needs.
    assert frame_element(empty) == "< frame 01ABCDEF 2.000000  >"
    assert frame_element(can.Message(arbitration_id=1, is_remote_frame=True)) is None
    assert frame_element(can.Message(arbitration_id=1, is_error_frame=True)) is None


def test_send_elements_are_parsed_strictly() -> None:
    msg = parse_send(["send", "7FF", "3", "1", "a", "ff"])
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (0x7FF, False, 3)
    assert bytes(msg.data) == b"\x01\x0a\xff"
    ext = parse_send(["send", "00000001", "0"])
    assert ext.is_extended_id and ext.arbitration_id == 1 and ext.dlc == 0
    for bad in (
        "send 800 0",  # standard id out of range
        "send 123 2 1",  # dlc does not match the data
        "send 123 9 1 2 3 4 5 6 7 8 9",  # not classic CAN
        "send 123 1 100",  # not a byte
        "send xyz 0",
        "send 123",
    ):
        with pytest.raises(SocketcandProtocolError):
            parse_send(bad.split())


# --------------------------------------------------------------------------- (1) server


@pytest.mark.parametrize("tcp_tune", [True, False])
def test_round_trip_with_python_can_client(
    server: SocketcandServer, local_bus: can.BusABC, client: ClientFactory, tcp_tune: bool
) -> None:
    bus = client(server.port, tcp_tune=tcp_tune)
    to_server = [
        std(0x001, bytes(range(8))),
        std(0x7FF, b""),
        std(0x123, b"\x00\xff"),
        can.Message(arbitration_id=0x1ABCDEF, data=b"\x10\x20\x30", is_extended_id=True),
    ]
    for msg in to_server:
        bus.send(msg)
    received = recv_until(local_bus, len(to_server))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in received] == [
        (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in to_server
    ]
    assert all(m.dlc == len(m.data) for m in received)

    # The client has sent, so its rawmode grace period is over: the bus reaches it.
    to_client = [std(i, bytes([i] * (i % 9))) for i in range(20)]
    to_client.append(can.Message(arbitration_id=0x1FFFFFFF, data=b"\xaa", is_extended_id=True))
    for msg in to_client:
        local_bus.send(msg)
    got = recv_until(bus, len(to_client))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in to_client
    ]
    # Nobody hears its own frames back.
    assert bus.recv(timeout=0.05) is None
    stats = server.stats()
    assert stats.frames_from_clients == len(to_server)
    assert stats.frames_to_clients == len(to_client)
    assert stats.bad_elements == 0


def test_frames_fan_out_between_clients(
    channel: str, local_bus: can.BusABC, client: ClientFactory
) -> None:
    # No grace period: this test sends nothing while a client is in its handshake.
    with SocketcandServer({"can0": channel}, rawmode_grace_s=0.0) as srv:
        a, b = client(srv.port), client(srv.port)
        a.send(std(0x100, b"a"))
        assert [m.arbitration_id for m in recv_until(b, 1)] == [0x100]
        assert [m.arbitration_id for m in recv_until(local_bus, 1)] == [0x100]
        b.send(std(0x200, b"b"))
        assert [m.arbitration_id for m in recv_until(a, 1)] == [0x200]
        assert [m.arbitration_id for m in recv_until(local_bus, 1)] == [0x200]
        # Nobody hears its own frames.
        assert a.recv(timeout=0.05) is None
        assert b.recv(timeout=0.05) is None
        assert srv.stats().connections_accepted == 2


def test_unknown_channel_is_refused(server: SocketcandServer, client: ClientFactory) -> None:
    with pytest.raises(can.CanError, match="could not open bus"):
        client(server.port, channel="can7")


def test_bad_elements_are_counted_and_the_connection_survives(
    server: SocketcandServer, local_bus: can.BusABC
) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=GENEROUS_S) as sock:

        def expect(reply: bytes) -> None:
            assert sock.recv(256) == reply

        expect(b"< hi >")
        sock.sendall(b"< open can0 >")
        expect(b"< ok >")
        sock.sendall(b"< rawmode >")
        expect(b"< ok >")
        # Split across writes, garbage in between, then a valid frame.
        sock.sendall(b"< send 123 2 1 >junk< bogus >< se")
        sock.sendall(b"nd 124 1 ff >< echo >")
        expect(b"< echo >")
        msg = local_bus.recv(timeout=GENEROUS_S)
        assert msg is not None and msg.arbitration_id == 0x124 and bytes(msg.data) == b"\xff"
        assert local_bus.recv(timeout=0.05) is None
    assert server.stats().bad_elements == 3


def test_frames_before_the_client_is_ready_are_held_back(
    channel: str, local_bus: can.BusABC, client: ClientFactory
) -> None:
    """A frame right behind rawmode's ok would break the client's handshake: frames wait
    until the client has sent something, or the grace period is over."""
    with SocketcandServer({"can0": channel}, rawmode_grace_s=60.0) as srv:
        bus = client(srv.port)
        local_bus.send(std(0x010, b"early"))
        assert wait_for(lambda: srv.stats().frames_not_forwarded == 1)
        bus.send(std(0x100, b""))  # the client is talking: its handshake is done
        assert recv_until(local_bus, 1)[0].arbitration_id == 0x100
        local_bus.send(std(0x011, b"reply"))
        assert [m.arbitration_id for m in recv_until(bus, 1)] == [0x011]
    with SocketcandServer({"can0": channel}, rawmode_grace_s=0.05) as srv:
        quiet = client(srv.port)
        time.sleep(0.2)
        local_bus.send(std(0x012, b"late"))
        assert [m.arbitration_id for m in recv_until(quiet, 1)] == [0x012]


def test_stop_closes_connected_clients(channel: str, client: ClientFactory) -> None:
    srv = SocketcandServer({"can0": channel})
    srv.start()
    bus = client(srv.port)
    assert wait_for(lambda: srv.stats().connections_open == 1)
    srv.stop()
    assert srv.stats().connections_open == 0
    assert not srv.running
    # The client sees the end of the stream as silence, not an exception.
    assert bus.recv(timeout=0.05) is None
    srv.stop()  # idempotent


def test_binds_loopback_only_by_default(server: SocketcandServer) -> None:
    assert server.host == "127.0.0.1"
    assert server.port > 0


# --------------------------------------------------------------------------- (2) driver


def test_driver_over_socketcand_drives_a_simulated_motor(
    server: SocketcandServer, channel: str, client: ClientFactory
) -> None:
    motor_bus = can.Bus(interface="virtual", channel=channel)
    motor = SimulatedAK80(motor_bus, 1)
    try:
        motor.set_joint_state(0.4, -1.5)
        with motor:
            driver = AK80Driver(client(server.port), 1, reply_timeout_s=REPLY_TIMEOUT_S)
            state = driver.enter_motor_mode()
            assert motor.in_motor_mode
            state = driver.command(torque_nm=4.0)
            assert state.motor_id == 1
            assert state.position_rad == pytest.approx(0.4, abs=LIMITS.position_step_rad)
            assert state.velocity_rad_s == pytest.approx(-1.5, abs=LIMITS.velocity_step_rad_s)
            assert state.torque_nm == pytest.approx(4.0, abs=2 * LIMITS.torque_step_nm)
            assert motor.applied_torque_nm == pytest.approx(4.0, abs=LIMITS.torque_step_nm)

            # (4) The watchdog: commands stop, torque drops to zero and the trip is kept.
            trips_before = len(motor.timeout_events)
            time.sleep(0.15)
            assert motor.applied_torque_nm == 0.0
            trips = motor.timeout_events[trips_before:]
            assert len(trips) == 1
            assert trips[0].since_last_command_s > 0.05

            driver.exit_motor_mode()
            assert not motor.in_motor_mode
    finally:
        motor_bus.shutdown()


# --------------------------------------------------------------------------- device frames


def test_sensor_frame_codec() -> None:
    truth = decode_truth(encode_truth(123456, 12.345, 99.999))
    assert truth == TruthFrame(123456, 12.35, 100.0)
    unknown = decode_truth(encode_truth(0, float("nan"), 0.0))
    assert unknown.left_phase_pct is None and unknown.right_phase_pct == 0.0
    assert encode_truth(0, float("nan"), 0.0)[4:6] == PHASE_UNKNOWN.to_bytes(2, "little")
    assert decode_heel_strike(encode_heel_strike(2**32 - 1), "right") == HeelStrikeFrame(
        "right", 2**32 - 1
    )
    assert parse_sensor_frame(std(SPEC.truth_id, encode_truth(5, 1.0, 2.0)), SPEC) == TruthFrame(
        5, 1.0, 2.0, 0.0
    )
    parsed = parse_sensor_frame(std(SPEC.right_heel_strike_id, encode_heel_strike(9)), SPEC)
    assert parsed == HeelStrikeFrame("right", 9, 0.0)
    assert parse_sensor_frame(std(0, bytes(8)), SPEC) is None
    with pytest.raises(ValueError):
        parse_sensor_frame(std(SPEC.truth_id, b"\x00"), SPEC)


@pytest.mark.parametrize(
    "changes",
    [
        {"population": "martian"},
        {"task": "XX"},
        {"speed_mps": 9.0},
        {"left_motor_id": 2},
        {"truth_id": 1},
        {"truth_id": 0x701},
        {"watchdog_timeout_s": 0.0},
        {"sensor_channel": "can0"},
    ],
)
def test_device_spec_rejects_bad_values(changes: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(SPEC, **changes)


# --------------------------------------------------------------------------- device thread


class DeviceThread:
    """run_device on a thread, as a test fixture."""

    def __init__(self, spec: DeviceSpec) -> None:
        self.ready: queue.Queue[dict[str, Any]] = queue.Queue()
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.shutdown = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._run, args=(spec,), name="device-under-test", daemon=True
        )
        self._thread.start()
        self.info = self.ready.get(timeout=30.0)
        assert self.info["kind"] == "ready", self.info

    def _run(self, spec: DeviceSpec) -> None:
        try:
            run_device(spec, self.ready, self.events, self.shutdown)
        except BaseException as error:  # reported by stop()
            self.error = error

    def stop(self) -> list[dict[str, Any]]:
        """Shut down, join, and return every event."""
        self.shutdown.set()
        self._thread.join(10.0)
        assert not self._thread.is_alive()
        assert self.error is None, self.error
        out: list[dict[str, Any]] = []
        while not self.events.empty():
            out.append(self.events.get_nowait())
        return out


@pytest.fixture
def device() -> Iterator[Callable[[DeviceSpec], DeviceThread]]:
    started: list[DeviceThread] = []

    def start(spec: DeviceSpec) -> DeviceThread:
        started.append(DeviceThread(spec))
        return started[-1]

    yield start
    for dev in started:
        if not dev.shutdown.is_set():
            dev.stop()


# --------------------------------------------------------------------------- (3) streaming


def test_device_streams_the_simulated_patient(
    device: Callable[[DeviceSpec], DeviceThread], client: ClientFactory
) -> None:
    recording = SPEC.simulate()
    dev = device(SPEC)
    bus = client(dev.info["port"])
    query = [std(m, encode_command(MitCommand(), LIMITS)) for m in SPEC.motor_ids]

    # A controller-like loop: both motors asked every 10 ms, every frame kept in order.
    frames: list[tuple[float, can.Message]] = []
    start = time.monotonic()
    next_query = start
    while (now := time.monotonic()) < start + 1.5:
        if now >= next_query:
            for command in query:
                bus.send(command)
            next_query += 0.01
        received = bus.recv(timeout=max(min(next_query, start + 1.5) - time.monotonic(), 0.0))
        if received is not None:
            frames.append((time.monotonic(), received))
    summary = [e for e in dev.stop() if e["kind"] == "device_summary"]

    truths: list[tuple[float, TruthFrame]] = []
    strikes: dict[str, list[int]] = {"left": [], "right": []}
    contacts: dict[str, list[tuple[int, bool]]] = {"left": [], "right": []}
    checked_replies = 0
    for local_s, msg in frames:
        sensor = parse_sensor_frame(msg, SPEC)
        if isinstance(sensor, TruthFrame):
            truths.append((local_s, sensor))
        elif isinstance(sensor, HeelStrikeFrame):
            strikes[sensor.side].append(sensor.sample)
        elif isinstance(sensor, FootswitchFrame):
            contacts[sensor.side].append((sensor.sample, sensor.contact))
        elif msg.arbitration_id == 0 and truths:
            state = decode_reply(msg.data, LIMITS)
            side = SPEC.motor_ids.index(state.motor_id)
            k = truths[-1][1].sample
            # The reply shows the joint state of the sample current when the motor
            # answered: the last announced one, or a neighbour (the truth frame and the
            # reply come from two threads of the device).
            candidates = np.radians(recording.hip_deg[max(k - 1, 0) : k + 2, side])
            assert np.min(np.abs(candidates - state.position_rad)) < 2 * LIMITS.position_step_rad
            checked_replies += 1

    # Truth: every sample, in order, at ~100 Hz, with the simulator's phases.
    samples = [t.sample for _, t in truths]
    assert len(samples) > 100
    assert samples == list(range(samples[0], samples[0] + len(samples)))
    rate_hz = (len(truths) - 1) / (truths[-1][0] - truths[0][0])
    assert 70.0 < rate_hz < 130.0
    for _, t in truths:
        assert t.left_phase_pct == pytest.approx(recording.phase_pct[t.sample, 0], abs=0.006)
        assert t.right_phase_pct == pytest.approx(recording.phase_pct[t.sample, 1], abs=0.006)

    # Heel strikes: exactly the simulator's, each on its sample (the frame goes out
    # just before that sample's truth frame, so the first sample's may be missed).
    first, last = samples[0], samples[-1]
    for side_index, side_name in enumerate(("left", "right")):
        expected = set(recording.heel_strike_indices(side_index).tolist())
        assert set(strikes[side_name]) <= expected
        inside = {k for k in expected if first < k <= last}
        assert inside, f"no {side_name} heel strike in the window: pick another spec"
        assert inside <= set(strikes[side_name])

    # Footswitch: contact on and off as footswitch_events times them, on their samples.
    on, off = footswitch_events(recording, seed=SPEC.seed)
    for side_index, side_name in enumerate(("left", "right")):
        got_on = {k for k, c in contacts[side_name] if c}
        got_off = {k for k, c in contacts[side_name] if not c}
        want_on = {int(k) for k in np.flatnonzero(on[:, side_index]) if first < k <= last}
        want_off = {int(k) for k in np.flatnonzero(off[:, side_index]) if first < k <= last}
        assert want_on and want_on <= got_on <= set(np.flatnonzero(on[:, side_index]).tolist())
        assert want_off <= got_off

    # Motor replies track the hip angle (~150 per motor in 1.5 s).
    assert checked_replies > 100
    assert summary and summary[0]["reason"] == "shutdown"
    assert summary[0]["watchdog_timeouts"] == 0


# --------------------------------------------------------------------------- (4) watchdog


def test_device_reports_watchdog_timeouts(
    device: Callable[[DeviceSpec], DeviceThread], client: ClientFactory
) -> None:
    dev = device(SPEC)
    driver = AK80Driver(client(dev.info["port"]), SPEC.left_motor_id, reply_timeout_s=1.0)
    driver.enter_motor_mode()
    next_command = time.monotonic()
    for _ in range(20):  # 200 ms of 2 N·m at 100 Hz
        driver.command(torque_nm=2.0)
        next_command += 0.01
        time.sleep(max(next_command - time.monotonic(), 0.0))
    last_command_s = time.monotonic()
    # Commands stop: the motor must trip (50 ms) and the device must say so. (A stalled
    # machine may trip it earlier too, between two commands; those do not count here.)
    trip: dict[str, Any] | None = None
    deadline = time.monotonic() + GENEROUS_S
    while trip is None and time.monotonic() < deadline:
        try:
            event = dev.events.get(timeout=0.1)
        except queue.Empty:
            continue
        if event["kind"] == "watchdog_timeout" and event["monotonic_s"] > last_command_s:
            trip = event
    events = dev.stop()
    assert trip is not None, "no watchdog_timeout event"
    assert trip["motor_id"] == SPEC.left_motor_id and trip["side"] == "left"
    assert trip["since_last_command_ms"] > 50.0
    summary = next(e for e in events if e["kind"] == "device_summary")
    assert summary["watchdog_timeouts_by_side"]["left"] >= 1
    assert summary["watchdog_timeouts_by_side"]["right"] == 0
    assert summary["max_abs_applied_torque_nm"]["left"] == pytest.approx(2.0, abs=0.05)
    assert summary["final_applied_torque_nm"] == {"left": 0.0, "right": 0.0}


def test_run_device_reports_a_failed_start(channel: str) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        spec = DeviceSpec("able-bodied", 0, "LG", 1.0, 1.0, port=int(taken.getsockname()[1]))
        ready: queue.Queue[dict[str, Any]] = queue.Queue()
        with pytest.raises(OSError):
            run_device(spec, ready, queue.Queue(), threading.Event())
    message = ready.get_nowait()
    assert message["kind"] == "error" and "Address already in use" in message["error"]


# --------------------------------------------------------------------------- (5) process


def test_device_in_its_own_process(client: ClientFactory) -> None:
    process, port, events, shutdown = start_device_process(SPEC)
    try:
        assert process.pid != os.getpid()
        bus = client(port)
        driver = AK80Driver(bus, SPEC.right_motor_id, reply_timeout_s=REPLY_TIMEOUT_S)
        state = driver.command()
        assert state.motor_id == SPEC.right_motor_id

        # Command -> reply round trips across the process boundary (measured, not
        # asserted: it depends on the machine).
        latencies_ms = []
        for _ in range(200):
            t0 = time.perf_counter()
            driver.command()
            latencies_ms.append((time.perf_counter() - t0) * 1e3)
        p50, p99, worst = np.percentile(latencies_ms, [50, 99, 100])
        print(
            f"\nsocketcand command->reply round trip over {len(latencies_ms)} exchanges: "
            f"p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {worst:.3f} ms"
        )

        truths = [
            t
            for m in recv_until(bus, 60)
            if isinstance(t := parse_sensor_frame(m, SPEC), TruthFrame)
        ]
        assert len(truths) >= 10
        assert all(b.sample > a.sample for a, b in zip(truths, truths[1:], strict=False))
    finally:
        t0 = time.monotonic()
        exitcode = stop_device_process(process, shutdown)
        stop_s = time.monotonic() - t0
    assert exitcode == 0
    assert stop_s < 5.0
    summary = events.get(timeout=GENEROUS_S)
    while summary["kind"] != "device_summary":
        summary = events.get(timeout=GENEROUS_S)
    assert summary["reason"] == "shutdown" and summary["ticks"] > 0
    events.close()


def _orphan_a_device(
    ready: MpQueue[dict[str, Any]],
    events: MpQueue[dict[str, Any]],
    shutdown: MpEvent,
    report: Connection,
    wait_until_streaming: bool,
) -> None:
    """Start a device process, report its pid, then die the way a crashed controller
    does (no clean-up, no shutdown)."""
    ctx = multiprocessing.get_context("spawn")
    process = ctx.Process(
        target=run_device,
        args=(SPEC, ready, events, shutdown),
        kwargs={"parent_pid": os.getpid()},
        daemon=True,
    )
    process.start()
    if wait_until_streaming:
        assert ready.get(timeout=60.0)["kind"] == "ready"
    report.send(process.pid)  # synchronous, unlike a queue
    os._exit(0)


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            state = fh.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state in ("Z", "X")  # exited; only not yet reaped by its new parent


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process state from /proc")
@pytest.mark.parametrize("wait_until_streaming", [True, False], ids=["streaming", "starting"])
def test_device_stops_when_its_parent_dies(wait_until_streaming: bool) -> None:
    """Streaming: the parent check (every 10 ticks) sees it. Starting: the parent dies
    before the device runs, so os.getppid() never changes there; the expected parent
    pid catches it."""
    ctx = multiprocessing.get_context("spawn")
    # Created here, so this (surviving) process owns and frees their semaphores.
    ready: MpQueue[dict[str, Any]] = ctx.Queue()
    events: MpQueue[dict[str, Any]] = ctx.Queue()
    shutdown = ctx.Event()
    receiver, sender = ctx.Pipe(duplex=False)
    parent = ctx.Process(
        target=_orphan_a_device, args=(ready, events, shutdown, sender, wait_until_streaming)
    )
    parent.start()
    sender.close()
    try:
        assert receiver.poll(60.0), "the intermediate process did not report"
        device_pid = receiver.recv()
        parent.join(10.0)
        assert parent.exitcode == 0
        assert wait_for(lambda: _gone(device_pid), timeout_s=10.0), "orphaned device runs on"
    finally:
        receiver.close()
        for q in (ready, events):
            q.close()
    assert not shutdown.is_set()
