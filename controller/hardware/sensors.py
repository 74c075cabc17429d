"""CAN frames of the foot sensors (and of the simulator's truth channel): ids and codecs.

Where this sits in the data flow: besides the two motors' replies, the exoskeleton's bus
carries gait events from the feet. :class:`controller.hardware.exo.CanExoskeleton` decodes them
here each tick and turns the configured source into heel strikes for the loop; the
simulated exoskeleton (:mod:`controller.sim.device`) encodes the same frames, so the
controller cannot tell it from a lab's sensors. This module imports nothing of the
simulator, so the hardware path (``device = "can"``) loads none of it.

Frames (standard 11-bit ids, multi-byte fields little-endian; ids from
``[heel_strikes]`` in config, defaults below):

* **heel strike** ``0x701`` left, ``0x702`` right, DLC 4: ``u32`` sample index of the
  heel strike, sent on that sample (a force-plate treadmill bridge's contact event).
* **footswitch** ``0x703`` left, ``0x704`` right, DLC 5: ``u32`` sample index, ``u8``
  heel contact (1: the heel switch closed, contact on; 0: it opened, contact off). Sent
  on each edge of a heel switch (an FSR under the heel), as a footswitch bridge sends
  it. The contact-on edge is the heel strike.
* **truth** ``0x710``, DLC 8 (simulation only): ``u32`` sample index, ``u16`` left
  phase and ``u16`` right phase in units of 0.01 % (0..10000; ``0xFFFF`` unknown). The
  controller records it; it never feeds the estimator. With ``device = "can"`` there is
  no truth id.

The sample index is the sender's own 100 Hz counter: the controller uses the frame's
arrival, not the index, so a bridge may count from any value (it wraps at 2**32).
Ids above ``0x700`` lose arbitration to the motor exchange (host id 0, motor ids 1
and 2), so sensor traffic can never delay a torque command.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Final, Literal, Protocol

import can

from controller.core.config import HeelStrikesConfig
from controller.core.tables import HeelStrikeSource

Side = Literal["left", "right"]
SIDES: Final[tuple[Side, Side]] = ("left", "right")

DEFAULT_LEFT_HEEL_STRIKE_ID: Final = 0x701
DEFAULT_RIGHT_HEEL_STRIKE_ID: Final = 0x702
DEFAULT_LEFT_FOOTSWITCH_ID: Final = 0x703
DEFAULT_RIGHT_FOOTSWITCH_ID: Final = 0x704
DEFAULT_TRUTH_ID: Final = 0x710
#: Phase value of a truth frame when the simulator's phase is not finite.
PHASE_UNKNOWN: Final = 0xFFFF
#: Truth phases are sent in units of 0.01 %.
PHASE_SCALE: Final = 100.0
MAX_STANDARD_ID: Final = 0x7FF

_HEEL_STRIKE: Final = struct.Struct("<I")
_FOOTSWITCH: Final = struct.Struct("<IB")
_TRUTH: Final = struct.Struct("<IHH")


@dataclass(frozen=True)
class HeelStrikeFrame:
    side: Side
    sample: int
    #: Receive time as python-can stamps it (interface clock, seconds).
    timestamp_s: float = 0.0


@dataclass(frozen=True)
class FootswitchFrame:
    side: Side
    sample: int
    #: True: heel contact began (the heel strike); False: the heel left the ground.
    contact: bool
    timestamp_s: float = 0.0


@dataclass(frozen=True)
class TruthFrame:
    sample: int
    #: None where the simulator's phase was not finite.
    left_phase_pct: float | None
    right_phase_pct: float | None
    timestamp_s: float = 0.0


SensorFrame = HeelStrikeFrame | FootswitchFrame | TruthFrame


@dataclass(frozen=True)
class SensorIds:
    """Which CAN ids carry which sensor frames on one bus."""

    left_heel_strike_id: int = DEFAULT_LEFT_HEEL_STRIKE_ID
    right_heel_strike_id: int = DEFAULT_RIGHT_HEEL_STRIKE_ID
    left_footswitch_id: int = DEFAULT_LEFT_FOOTSWITCH_ID
    right_footswitch_id: int = DEFAULT_RIGHT_FOOTSWITCH_ID
    #: The simulator's truth channel; None on a real bus.
    truth_id: int | None = None
    #: Which frames become the loop's heel strikes: ``force-plate`` (heel-strike frames),
    #: ``footswitch`` (contact-on edges) or ``kinematic`` (none: the loop's detectors);
    #: either spelling of :class:`HeelStrikeSource` is taken (and kept as the enum).
    source: HeelStrikeSource = HeelStrikeSource.FORCE_PLATE

    def __post_init__(self) -> None:
        ids = [*self.heel_strike_ids, *self.footswitch_ids]
        if self.truth_id is not None:
            ids.append(self.truth_id)
        if not all(0 <= i <= MAX_STANDARD_ID for i in ids) or len(set(ids)) != len(ids):
            raise ValueError(f"sensor ids must be distinct standard CAN ids, got {ids}")
        object.__setattr__(self, "source", HeelStrikeSource.parse(self.source))

    @classmethod
    def from_config(cls, cfg: HeelStrikesConfig, *, truth_id: int | None = None) -> SensorIds:
        return cls(
            left_heel_strike_id=cfg.left_id,
            right_heel_strike_id=cfg.right_id,
            left_footswitch_id=cfg.footswitch_left_id,
            right_footswitch_id=cfg.footswitch_right_id,
            truth_id=truth_id,
            source=HeelStrikeSource.parse(cfg.source),
        )

    @property
    def heel_strike_ids(self) -> tuple[int, int]:
        return (self.left_heel_strike_id, self.right_heel_strike_id)

    @property
    def footswitch_ids(self) -> tuple[int, int]:
        return (self.left_footswitch_id, self.right_footswitch_id)


class HasSensorIds(Protocol):
    """Anything that can say which ids its sensors use (e.g. the simulator's DeviceSpec)."""

    def sensor_ids(self) -> SensorIds: ...


def as_sensor_ids(ids: SensorIds | HasSensorIds) -> SensorIds:
    return ids if isinstance(ids, SensorIds) else ids.sensor_ids()


# --------------------------------------------------------------------------- codecs


def encode_heel_strike(sample: int) -> bytes:
    return _HEEL_STRIKE.pack(sample & 0xFFFFFFFF)


def decode_heel_strike(
    data: bytes | bytearray, side: Side, *, timestamp_s: float = 0.0
) -> HeelStrikeFrame:
    """Unpack a heel-strike frame; ``ValueError`` unless it has 4 bytes."""
    if len(data) != _HEEL_STRIKE.size:
        raise ValueError(f"heel-strike frame has {len(data)} bytes, expected {_HEEL_STRIKE.size}")
    (sample,) = _HEEL_STRIKE.unpack(bytes(data))
    return HeelStrikeFrame(side, sample, timestamp_s)


def encode_footswitch(sample: int, contact: bool) -> bytes:
    return _FOOTSWITCH.pack(sample & 0xFFFFFFFF, 1 if contact else 0)


def decode_footswitch(
    data: bytes | bytearray, side: Side, *, timestamp_s: float = 0.0
) -> FootswitchFrame:
    """Unpack a footswitch frame; ``ValueError`` unless it has 5 bytes and contact 0 or 1."""
    if len(data) != _FOOTSWITCH.size:
        raise ValueError(f"footswitch frame has {len(data)} bytes, expected {_FOOTSWITCH.size}")
    sample, contact = _FOOTSWITCH.unpack(bytes(data))
    if contact not in (0, 1):
        raise ValueError(f"footswitch contact byte must be 0 or 1, got {contact}")
    return FootswitchFrame(side, sample, bool(contact), timestamp_s)


def encode_truth(sample: int, left_phase_pct: float, right_phase_pct: float) -> bytes:
    return _TRUTH.pack(sample & 0xFFFFFFFF, _phase_raw(left_phase_pct), _phase_raw(right_phase_pct))


def decode_truth(data: bytes | bytearray, *, timestamp_s: float = 0.0) -> TruthFrame:
    """Unpack a truth frame; ``ValueError`` unless it has 8 bytes."""
    if len(data) != _TRUTH.size:
        raise ValueError(f"truth frame has {len(data)} bytes, expected {_TRUTH.size}")
    sample, left, right = _TRUTH.unpack(bytes(data))
    return TruthFrame(sample, _phase_pct(left), _phase_pct(right), timestamp_s)


def parse_sensor_frame(msg: can.Message, ids: SensorIds | HasSensorIds) -> SensorFrame | None:
    """Decode ``msg`` if it is one of the sensor frames of ``ids``; None for any other frame.

    Raises ``ValueError`` for a frame on a sensor id with the wrong length or content.
    """
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
        return None
    spec = as_sensor_ids(ids)
    arb = msg.arbitration_id
    if spec.truth_id is not None and arb == spec.truth_id:
        return decode_truth(msg.data, timestamp_s=msg.timestamp)
    for side, hs_id, fs_id in zip(SIDES, spec.heel_strike_ids, spec.footswitch_ids, strict=True):
        if arb == hs_id:
            return decode_heel_strike(msg.data, side, timestamp_s=msg.timestamp)
        if arb == fs_id:
            return decode_footswitch(msg.data, side, timestamp_s=msg.timestamp)
    return None


def _phase_raw(phase_pct: float) -> int:
    if not math.isfinite(phase_pct):
        return PHASE_UNKNOWN
    return min(max(math.floor(phase_pct * PHASE_SCALE + 0.5), 0), 10000)


def _phase_pct(raw: int) -> float | None:
    return None if raw == PHASE_UNKNOWN else raw / PHASE_SCALE
