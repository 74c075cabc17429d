"""Foot-sensor frames: codecs, routing by the configured source, the simulated footswitch,
and a hardware path that loads nothing of the simulator."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from controller.core.config import REPO_ROOT, Config, HeelStrikesConfig
from controller.hardware.exo import CanExoskeleton
from controller.hardware.sensors import (
    FootswitchFrame,
    HeelStrikeFrame,
    SensorIds,
    decode_footswitch,
    encode_footswitch,
    encode_heel_strike,
    encode_truth,
    parse_sensor_frame,
)


def std(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_footswitch_codec_round_trips_and_refuses_bad_frames() -> None:
    assert decode_footswitch(encode_footswitch(7, True), "left") == FootswitchFrame("left", 7, True)
    assert decode_footswitch(encode_footswitch(2**32 + 3, False), "right").sample == 3
    with pytest.raises(ValueError, match="5"):
        decode_footswitch(b"\x00\x00\x00\x00", "left")
    with pytest.raises(ValueError, match="0 or 1"):
        decode_footswitch(b"\x00\x00\x00\x00\x02", "left")


def test_parse_routes_by_configured_ids() -> None:
    ids = SensorIds.from_config(
        HeelStrikesConfig(left_id=0x720, right_id=0x721, footswitch_left_id=0x730)
    )
    assert parse_sensor_frame(std(0x721, encode_heel_strike(4)), ids) == HeelStrikeFrame(
        "right", 4, 0.0
    )
    assert parse_sensor_frame(std(0x730, encode_footswitch(5, True)), ids) == FootswitchFrame(
        "left", 5, True, 0.0
    )
    # The default ids mean nothing here, and there is no truth channel on a real bus.
    assert parse_sensor_frame(std(0x701, encode_heel_strike(4)), ids) is None
    assert parse_sensor_frame(std(0x710, encode_truth(1, 2.0, 3.0)), ids) is None
    with pytest.raises(ValueError):
        parse_sensor_frame(std(0x730, b"\x01"), ids)
    with pytest.raises(ValueError, match="distinct"):
        SensorIds(left_heel_strike_id=0x703)


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = can.Bus(interface="virtual", channel="sensors-test")
    b = can.Bus(interface="virtual", channel="sensors-test")
    yield a, b
    a.shutdown()
    b.shutdown()


@pytest.mark.parametrize("source", ["force_plate", "footswitch", "kinematic"])
def test_only_the_configured_source_makes_heel_strikes(
    buses: tuple[can.BusABC, can.BusABC], source: str
) -> None:
    exo_bus, sensor_bus = buses
    cfg = Config(heel_strikes=HeelStrikesConfig(source=source))
    exo = CanExoskeleton.from_config(exo_bus, cfg)
    got = []
    for frames in (
        [std(0x701, encode_heel_strike(1))],  # force plate, left
        [std(0x704, encode_footswitch(2, True))],  # footswitch right: contact on
        [std(0x704, encode_footswitch(3, True))],  # still on: no new strike
        [std(0x704, encode_footswitch(4, False)), std(0x704, encode_footswitch(5, True))],
    ):
        for f in frames:
            sensor_bus.send(f)
        time.sleep(0.005)
        reading = exo.read()
        assert reading.faults == [] and reading.truth_phase_pct is None
        got.append(reading.heel_strikes)
    expected = {
        "force_plate": [(True, False), (False, False), (False, False), (False, False)],
        "footswitch": [(False, False), (False, True), (False, False), (False, True)],
        "kinematic": [(False, False)] * 4,
    }[source]
    assert got == expected
    assert exo.contact == [False, True]


def test_a_malformed_sensor_frame_is_a_named_fault(buses: tuple[can.BusABC, can.BusABC]) -> None:
    exo_bus, sensor_bus = buses
    exo = CanExoskeleton.from_config(exo_bus, Config())
    sensor_bus.send(std(0x703, b"\x00"))
    time.sleep(0.005)
    faults = exo.read().faults
    assert len(faults) == 1 and faults[0].startswith("malformed_sensor_frame: ")


def test_truth_frames_are_read_only_when_a_truth_id_is_given(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    exo_bus, sensor_bus = buses
    exo = CanExoskeleton.from_config(exo_bus, Config(), truth_id=0x710)
    sensor_bus.send(std(0x710, encode_truth(9, 12.5, 60.0)))
    time.sleep(0.005)
    assert exo.read().truth_phase_pct == (12.5, 60.0)


def test_simulated_footswitch_follows_heel_strike_and_heel_rise() -> None:
    from controller.control.gait_events import FootswitchModel
    from controller.sim import device, gait

    subject = gait.make_subject("hemiplegic", 2)
    rec = gait.simulate(subject, [gait.Segment("LG", 1.0, 60)], seed=4)
    on, off = device.footswitch_events(rec, seed=4)
    again = device.footswitch_events(rec, seed=4)
    assert np.array_equal(on, again[0]) and np.array_equal(off, again[1])  # seeded
    for side in range(2):
        hs = rec.heel_strike_indices(side)
        on_idx = np.flatnonzero(on[:, side])
        assert len(on_idx) == len(hs)
        # The evaluation's heel-FSR model: one late bias per donning (15 ms, sd 10 ms),
        # jitter of sd 10 ms around it.
        lag = (on_idx - hs) * 10.0  # ms at 100 Hz
        assert -15.0 < np.mean(lag) < 45.0
        assert 7.0 < np.std(lag) < 14.0
        closes, _ = FootswitchModel().contacts(hs, hs.astype(float), len(rec), 4, foot=side)
        np.testing.assert_array_equal(on_idx, closes)
        # Heel off half-way through stance, before the next heel strike.
        off_idx = np.flatnonzero(off[:, side])
        stance = subject.sides[side].stance_fraction
        stride = np.median(np.diff(hs))
        rel = (off_idx[: len(hs) - 1] - hs[: len(off_idx[: len(hs) - 1])]) / stride
        assert np.allclose(np.median(rel), 0.5 * stance, atol=0.03)
    # A configurable delay moves every contact later by that much.
    exact = FootswitchModel(bias_ms=50.0, jitter_sd_ms=0.0, donning_sd_ms=0.0)
    late_on, _ = device.footswitch_events(rec, model=exact)
    assert np.array_equal(np.flatnonzero(late_on[:, 0]), rec.heel_strike_indices(0) + 5)


def test_the_can_path_imports_nothing_of_the_simulator() -> None:
    code = """
import sys, can
from controller.core.config import load_config
from controller.hardware.exo import CanExoskeleton
from controller.hardware import bringup, sensors, bus_faults
cfg = load_config("configs/lab.toml")
bus = can.Bus(interface="virtual", channel="x")
exo = CanExoskeleton.from_config(bus, cfg)
exo.read(); exo.send((0.0, 0.0)); bus.shutdown()
sim = sorted(m for m in sys.modules if m.startswith("controller.sim"))
print("SIM:" + ",".join(sim))
"""
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert "SIM:\n" in out, out
