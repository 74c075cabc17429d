"""Bad sensor and bus input on the real CAN path (issue 8, part 4), without hardware.

A python-can ``virtual`` bus pair: :class:`controller.hardware.exo.CanExoskeleton` (and its AK80-9
drivers) on one end, this test playing both motors on the other. Before each tick the
"motors" put their replies on the bus (hip angles of a simulated hemiplegic subject,
encoded with ``encode_reply``), optionally corrupted or mixed with junk; the test then
drives ``ControlLoop.step`` on a fake clock and decodes the torque commands the driver
put on the bus (``decode_command``). Every case checks that each torque sent is finite and
within the configured limit, that the bad input is logged, and that the trial recovers
from transient bad input or ends at zero torque with a fault for persistent faults.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest

from controller.control.loop import ControlLoop, LoopSpec
from controller.control.torque import TorqueProfiles
from controller.core.config import REPO_ROOT, Config, load_config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.estimator.tcn import TCN
from controller.hardware.ak80_9 import (
    MotorError,
    decode_command,
    encode_reply,
    fault_kind_for_error_code,
)
from controller.hardware.exo import CanExoskeleton
from controller.hardware.motor import FaultKind, MotorState
from controller.hardware.motor_models import MitLimits
from controller.sim import gait

MODELS = REPO_ROOT / "configs" / "models"
LIMITS = MitLimits()
MOTOR_IDS = (1, 2)
RATE_HZ = 100
WARMUP = 250  # ticks of good input: estimator window filled, torque faded in
_channels = itertools.count()


@pytest.fixture(scope="module")
def models() -> list[TCN]:
    return [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]


@pytest.fixture(scope="module")
def walk() -> gait.GaitRecording:
    subject = gait.make_subject("hemiplegic", 5)
    return gait.simulate(subject, [gait.Segment("LG", 0.8, 12)], 7)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class Rig:
    """The exoskeleton's CAN end under a ControlLoop, and the motors' end in the test."""

    def __init__(self, models: list[TCN], walk: gait.GaitRecording) -> None:
        self.cfg: Config = load_config()
        channel = f"bad-input-{next(_channels)}"
        self.exo_bus = can.Bus(interface="virtual", channel=channel)
        self.motor_bus = can.Bus(interface="virtual", channel=channel)
        self.clock = FakeClock()
        self.exo = CanExoskeleton(self.exo_bus, clock=self.clock)
        profiles = TorqueProfiles.load(
            self.cfg.resolve(self.cfg.paths.torque_profiles_dir), self.cfg.control.torque_limit_nm
        )
        spec = LoopSpec(
            # Assisting from the start (the gate's start-up hold is tested on its own):
            # bad input must meet torque to fade.
            TrialSpec(
                Task.LG,
                0.8,
                adapt=False,
                heel_strikes=HeelStrikeSource.FORCE_PLATE,
                assist_gating=False,
            ),
            len(walk) / RATE_HZ,
        )
        self.loop = ControlLoop(
            self.cfg, spec, self.exo, models, profiles, clock=self.clock, sleep=self.clock.sleep
        )
        self.walk = walk
        self.k = 0
        self.returned: list[tuple[float, float]] = []  # what step() sent
        self.on_bus: list[tuple[float, float]] = []  # what reached the motors, decoded

    def close(self) -> None:
        self.exo_bus.shutdown()
        self.motor_bus.shutdown()

    # --- the motors' end -------------------------------------------------------------
    def reply(self, side: int, hip_deg: float | None = None, error_code: int = 0) -> can.Message:
        hip = float(self.walk.hip_deg[self.k, side]) if hip_deg is None else hip_deg
        last = self.on_bus[-1][side] if self.on_bus else 0.0
        state = MotorState(
            motor_id=MOTOR_IDS[side],
            position_rad=math.radians(hip),
            velocity_rad_s=0.0,
            torque_nm=last,
            temperature_c=35.0,
            error_code=error_code,
        )
        return can.Message(
            arbitration_id=MOTOR_IDS[side],
            data=encode_reply(state, LIMITS),
            is_extended_id=False,
        )

    def good(self) -> list[can.Message]:
        return [self.reply(0), self.reply(1)]

    def tick(self, frames: list[can.Message] | None = None) -> tuple[float, float]:
        """Put ``frames`` (default: both good replies) on the bus, then run one tick."""
        for msg in self.good() if frames is None else frames:
            self.motor_bus.send(msg)
        cmd = self.loop.step(self.clock())
        self.returned.append(cmd)
        got: dict[int, float] = {}
        while (msg := self.motor_bus.recv(timeout=0.0)) is not None:
            got[msg.arbitration_id] = decode_command(bytes(msg.data), LIMITS).torque_nm
        assert set(got) == set(MOTOR_IDS), f"tick {self.k}: commands on ids {sorted(got)}"
        self.on_bus.append((got[1], got[2]))
        self.clock.t += 1.0 / RATE_HZ
        self.k += 1
        return cmd

    def run(self, n: int, frames: Callable[[], list[can.Message]] | None = None) -> None:
        for _ in range(n):
            self.tick(None if frames is None else frames())

    # --- checks ----------------------------------------------------------------------
    def assert_torque_safe(self) -> None:
        limit = self.cfg.control.torque_limit_nm
        step = LIMITS.torque_step_nm
        for sent in (np.array(self.returned), np.array(self.on_bus)):
            assert np.all(np.isfinite(sent))
            assert np.max(np.abs(sent)) <= limit + step
        assert np.max(np.abs(self.returned)) <= limit

    def max_torque(self, start: int, stop: int | None = None) -> float:
        return float(np.max(np.abs(np.array(self.returned[start:stop]))))

    def assert_ended_safe(self, since: int, why: str) -> None:
        fault = self.loop.summary()["fault"]
        assert fault is not None and why in fault, fault
        assert any(line.startswith("error: fault:") for line in self.loop.log)
        after = np.array(self.returned[since:])
        assert np.all(after == 0.0), "torque after the fault must be zero"
        assert np.max(np.abs(np.array(self.on_bus[since:]))) <= LIMITS.torque_step_nm
        # The latch holds: good input again does not bring torque back.
        self.run(30)
        assert np.all(np.array(self.returned[-30:]) == 0.0)

    def assert_recovered(self, since: int) -> None:
        assert self.loop.summary()["fault"] is None
        self.run(150)
        assert self.max_torque(-100) > 1.0, "torque did not resume after the bad input"


@pytest.fixture
def rig(models: list[TCN], walk: gait.GaitRecording) -> Iterator[Rig]:
    r = Rig(models, walk)
    try:
        r.run(WARMUP)
        assert r.max_torque(WARMUP - 50) > 1.0, "warm-up did not reach assistance"
        assert r.loop.summary()["fault"] is None and not r.loop.log
        yield r
        r.assert_torque_safe()
    finally:
        r.close()


def _warned(rig: Rig, side: str, status: str) -> bool:
    return f"warning: {side} encoder: {status}; holding, torque fades" in rig.loop.log


# --------------------------------------------------------------------------- out of range


def test_out_of_range_angle_for_a_moment_is_held_then_recovers(rig: Rig) -> None:
    rig.run(20, lambda: [rig.reply(0, hip_deg=150.0), rig.reply(1)])
    inputs = rig.loop.summary()["inputs"]["left"]
    assert inputs["out_of_range"] == 20 and _warned(rig, "left", "out_of_range")
    assert rig.max_torque(-5) < rig.max_torque(WARMUP - 50, WARMUP), "torque did not fade"
    rig.assert_recovered(rig.k)


def test_out_of_range_angle_that_persists_ends_at_zero_torque(rig: Rig) -> None:
    start = rig.k
    rig.run(100, lambda: [rig.reply(0), rig.reply(1, hip_deg=-150.0)])
    assert _warned(rig, "right", "out_of_range")
    first_zero = next(i for i in range(start, rig.k) if rig.returned[i] == (0.0, 0.0))
    assert first_zero - start <= 0.5 * RATE_HZ + 2
    rig.assert_ended_safe(first_zero, "right encoder input bad for too long")


# --------------------------------------------------------------------------- frozen encoder


def test_frozen_encoder_for_one_second_ends_safe(rig: Rig) -> None:
    frozen = rig.reply(0)
    start = rig.k
    rig.run(100, lambda: [frozen, rig.reply(1)])
    assert _warned(rig, "left", "frozen")
    assert rig.loop.summary()["inputs"]["left"]["frozen"] > 0
    first_zero = next(i for i in range(start, rig.k) if rig.returned[i] == (0.0, 0.0))
    rig.assert_ended_safe(first_zero, "left encoder input bad for too long")


def test_short_freeze_is_flagged_and_recovers(rig: Rig) -> None:
    frozen = rig.reply(1)
    rig.run(60, lambda: [rig.reply(0), frozen])  # frozen flagged after 0.5 s
    assert _warned(rig, "right", "frozen")
    rig.assert_recovered(rig.k)


# --------------------------------------------------------------------------- missing replies


def test_missing_replies_go_stale_then_recover(rig: Rig) -> None:
    rig.run(15, lambda: [rig.reply(1)])  # the left motor stops answering for 150 ms
    assert rig.loop.summary()["inputs"]["left"]["stale"] >= 10 and _warned(rig, "left", "stale")
    rig.assert_recovered(rig.k)


def test_replies_that_stop_for_good_end_safe(rig: Rig) -> None:
    start = rig.k
    rig.run(80, lambda: [])
    assert _warned(rig, "left", "stale") and _warned(rig, "right", "stale")
    first_zero = next(i for i in range(start, rig.k) if rig.returned[i] == (0.0, 0.0))
    assert first_zero - start <= 0.5 * RATE_HZ + 3
    rig.assert_ended_safe(first_zero, "encoder input bad for too long")


# --------------------------------------------------------------------------- unknown CAN ids


def _junk(rng: random.Random, n: int) -> list[can.Message]:
    out = []
    for _ in range(n):
        arb = rng.choice([i for i in range(3, 0x800) if i not in MOTOR_IDS])
        size = rng.randint(0, 8)
        out.append(
            can.Message(
                arbitration_id=arb,
                data=bytes(rng.getrandbits(8) for _ in range(size)),
                is_extended_id=False,
            )
        )
    return out


def test_a_burst_of_unknown_ids_delays_replies_by_a_few_ticks_only(rig: Rig) -> None:
    rng = random.Random(8)
    junk = _junk(rng, 300)
    max_frames = rig.exo.max_frames
    assert len(junk) > 4 * max_frames
    rig.tick(junk + rig.good())
    # The first ticks read max_frames frames each and leave the rest: never blocked.
    assert rig.exo.bursts >= 1 and rig.exo.unknown_frames == max_frames
    start = rig.k
    while rig.exo.unknown_frames < len(junk):
        rig.tick()
        assert rig.k - start < 8, "the burst was not drained within a few ticks"
    drained_at = rig.k
    assert drained_at - start <= math.ceil(len(junk) / max_frames)
    rig.run(3)
    assert rig.exo.unknown_frames == len(junk)
    s = rig.loop.summary()
    assert s["fault"] is None
    # Delayed replies are seen as stale while queued behind the burst, then good again.
    assert s["inputs"]["left"].get("stale", 0) <= drained_at - start + 1
    assert rig.loop.inputs[0].bad_for_s == 0.0 and rig.loop.inputs[1].bad_for_s == 0.0
    rig.assert_recovered(rig.k)


def test_a_sustained_flood_of_unknown_ids_never_unsafes_the_torque(rig: Rig) -> None:
    rng = random.Random(9)
    rig.run(60, lambda: _junk(rng, 150) + rig.good())
    assert rig.exo.bursts == 60
    rig.assert_torque_safe()


def test_a_sustained_flood_is_logged_and_ends_safe(rig: Rig) -> None:
    rng = random.Random(10)
    rig.run(60, lambda: _junk(rng, 150) + rig.good())
    log = "\n".join(rig.loop.log)
    assert "stale" in log or "flood" in log or "burst" in log, rig.loop.log
    assert rig.loop.summary()["fault"] is not None or rig.max_torque(-10) < 0.5


# --------------------------------------------------------------------------- malformed frames


@pytest.mark.parametrize("length", [0, 3, 7])
def test_wrong_length_frame_on_a_motor_id_latches_zero_torque(rig: Rig, length: int) -> None:
    bad = can.Message(arbitration_id=MOTOR_IDS[0], data=bytes(range(length)), is_extended_id=False)
    start = rig.k
    rig.tick([bad, *rig.good()])
    assert rig.returned[start] == (0.0, 0.0)
    rig.assert_ended_safe(start, f"left motor: {FaultKind.MALFORMED_FRAME}")


def test_reply_naming_another_motor_on_a_motor_id_is_a_fault(rig: Rig) -> None:
    msg = rig.reply(1)
    bad = can.Message(arbitration_id=MOTOR_IDS[0], data=msg.data, is_extended_id=False)
    start = rig.k
    rig.tick([bad, rig.reply(1)])
    rig.assert_ended_safe(start, f"left motor: {FaultKind.MALFORMED_FRAME}")


# --------------------------------------------------------------------------- motor error codes


@pytest.mark.parametrize("code", [int(c) for c in MotorError if c != MotorError.NONE])
def test_motor_error_codes_latch_zero_torque(rig: Rig, code: int) -> None:
    kind = fault_kind_for_error_code(code)
    assert kind is not None
    start = rig.k
    rig.tick([rig.reply(0), rig.reply(1, error_code=code)])
    assert rig.returned[start] == (0.0, 0.0)
    assert f"error code {code}" in str(rig.loop.fault)
    rig.assert_ended_safe(start, f"right motor: {kind}")
