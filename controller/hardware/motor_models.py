"""The motor models hipexo can drive, as tables: MIT-mode field ranges and gear ratio.

Where this sits: ``[motors] model`` names one of :data:`MOTOR_MODELS` (config
validation and its error messages list these names); ``[motors] firmware`` may name
another range table (a firmware release of that model with other ranges, defined in
``[motors.ranges.NAME]``). The MIT-mode driver (:mod:`controller.hardware.ak80_9`) and
the simulated motor (:mod:`controller.sim.sim_motor`) take the resulting
:class:`MitLimits`; nothing else about a model is written anywhere else, so adding a
CubeMars model that speaks MIT mode is one entry here.

Every MIT-mode field is a linear map of ``[min, max]`` onto ``[0, 2**bits - 1]``; a
wrong range silently scales every command, hence named tables rather than constants in
code. This module imports neither python-can nor the rest of the controller, so config
can use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

POSITION_BITS: Final = 16
VELOCITY_BITS: Final = 12
KP_BITS: Final = 12
KD_BITS: Final = 12
TORQUE_BITS: Final = 12

_RANGE_FIELDS: Final = (
    "position_max_rad",
    "velocity_max_rad_s",
    "torque_max_nm",
    "kp_max_nm_per_rad",
    "kd_max_nm_s_per_rad",
)


def quantization_step(x_min: float, x_max: float, bits: int) -> float:
    """Distance between two neighbouring levels of a ``bits``-wide field over the range."""
    return (x_max - x_min) / ((1 << bits) - 1)


@dataclass(frozen=True)
class MitRanges:
    """Ranges of the MIT-mode fields for one firmware release (output shaft).

    Defaults are the AK80-9 MIT-mode firmware this project targets. Position, velocity
    and torque are ``±max``; Kp and Kd run from 0 to max. A config defines its own
    table of this shape under ``[motors.ranges.NAME]``.
    """

    position_max_rad: float = 12.5
    velocity_max_rad_s: float = 50.0
    torque_max_nm: float = 18.0
    kp_max_nm_per_rad: float = 500.0
    kd_max_nm_s_per_rad: float = 5.0
    #: deg C = raw reply byte + offset. The CubeMars manual offsets the reply's
    #: temperature byte by -40 (raw 0..255 -> -40..215 deg C); set 0 for firmware that
    #: sends plain deg C. A wrong offset shifts over-temperature checks.
    temperature_offset_c: float = -40.0

    def range_errors(self) -> list[str]:
        """What is wrong with the ranges (each must be finite and > 0); empty if nothing."""
        errors = [
            f"{name} must be finite and > 0, got {getattr(self, name)!r}"
            for name in _RANGE_FIELDS
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0)
        ]
        if not math.isfinite(self.temperature_offset_c):
            errors.append("temperature_offset_c must be finite")
        return errors


@dataclass(frozen=True)
class MitLimits(MitRanges):
    """What the MIT-mode codec and the simulated motor need: the ranges and the gear.

    ``gear_ratio``: rotor turns per output turn. MIT-mode quantities are output-side
    already, so the codec does not use it; one rotor turn is the output's position
    ambiguity after power-up (the simulated motor's power cycle).
    """

    gear_ratio: float = 9.0

    def __post_init__(self) -> None:
        errors = self.range_errors()
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0.0):
            errors.append(f"gear_ratio must be finite and > 0, got {self.gear_ratio!r}")
        if errors:
            raise ValueError(f"MitLimits.{errors[0]}")

    @classmethod
    def of(cls, ranges: MitRanges, gear_ratio: float) -> MitLimits:
        """A range table with a gear ratio (raises ``ValueError`` for a bad range)."""
        values = {name: getattr(ranges, name) for name in MitRanges.__dataclass_fields__}
        return cls(**values, gear_ratio=gear_ratio)

    @property
    def position_step_rad(self) -> float:
        return quantization_step(-self.position_max_rad, self.position_max_rad, POSITION_BITS)

    @property
    def velocity_step_rad_s(self) -> float:
        return quantization_step(-self.velocity_max_rad_s, self.velocity_max_rad_s, VELOCITY_BITS)

    @property
    def torque_step_nm(self) -> float:
        return quantization_step(-self.torque_max_nm, self.torque_max_nm, TORQUE_BITS)

    @property
    def kp_step_nm_per_rad(self) -> float:
        return quantization_step(0.0, self.kp_max_nm_per_rad, KP_BITS)

    @property
    def kd_step_nm_s_per_rad(self) -> float:
        return quantization_step(0.0, self.kd_max_nm_s_per_rad, KD_BITS)


@dataclass(frozen=True)
class MotorModel:
    """One motor model: its MIT-mode ranges as shipped, its gear, where they come from."""

    name: str
    ranges: MitRanges
    gear_ratio: float
    source: str

    def limits(self, ranges: MitRanges | None = None) -> MitLimits:
        """The codec's limits: this model's gear with its own or another firmware's ranges."""
        return MitLimits.of(self.ranges if ranges is None else ranges, self.gear_ratio)


#: The models hipexo drives, by the name ``[motors] model`` uses. Only these tables
#: differ between models: the MIT-mode packing and the fault codes are the same for
#: every CubeMars AK-series motor.
MOTOR_MODELS: Final[dict[str, MotorModel]] = {
    model.name: model
    for model in (
        MotorModel(
            "ak80-9",
            MitRanges(),
            9.0,
            "CubeMars AK80-9 MIT-mode firmware (the ranges hipexo's motors run); other "
            "releases publish other velocity and torque ranges: name them in "
            "[motors.ranges.NAME]",
        ),
        MotorModel(
            "ak70-10",
            MitRanges(
                position_max_rad=12.5,
                velocity_max_rad_s=50.0,
                torque_max_nm=25.0,
                kp_max_nm_per_rad=500.0,
                kd_max_nm_s_per_rad=5.0,
            ),
            10.0,
            "CubeMars AK70-10, MIT mode: P ±12.5 rad, V ±50 rad/s, T ±25 N·m, Kp 0-500, "
            "Kd 0-5, 10:1 (the CubeMars AK-series driver manual's MIT-mode parameter "
            "table; the same figures as the open TMotorCANControl mit_can table). Not "
            "run on hardware by hipexo: check the motor's firmware in the CubeMars tool",
        ),
    )
}


def motor_model(name: str) -> MotorModel:
    """The model ``name`` names; ``KeyError`` naming the accepted ones otherwise."""
    try:
        return MOTOR_MODELS[name]
    except KeyError:
        raise KeyError(
            f"no motor model {name!r}; accepted: {', '.join(sorted(MOTOR_MODELS))}"
        ) from None
