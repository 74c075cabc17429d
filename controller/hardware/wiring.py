"""How the two hip motors are wired and ranged, from ``[motors]`` in config.

Shared by :class:`controller.hardware.exo.CanExoskeleton` (the 100 Hz path) and
:mod:`controller.hardware.bringup` (which must stay light: ``hipexo hw check`` imports
neither the estimator nor torch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import can

from controller.core.config import MotorsConfig
from controller.hardware.ak80_9 import AK80Driver
from controller.hardware.motor import Motor
from controller.hardware.motor_models import MitLimits

#: Wait per try for a reply while enabling or bringing up: the first frames through a
#: user-space bridge (socketcand) on a busy host can take tens of ms; a real bus answers
#: in well under 1 ms.
ENABLE_WAIT_S: Final = 0.1


@dataclass(frozen=True)
class ExoWiring:
    left_motor_id: int = 1
    right_motor_id: int = 2
    #: Sign per side from motor position/torque to hip flexion.
    direction: tuple[float, float] = (1.0, 1.0)

    @classmethod
    def from_config(cls, motors: MotorsConfig) -> ExoWiring:
        return cls(motors.left_id, motors.right_id, (motors.direction[0], motors.direction[1]))


def limits_from_config(motors: MotorsConfig) -> MitLimits:
    """The MIT ranges ``[motors]`` names (model, firmware) with the model's gear ratio."""
    return motors.limits()


def make_motors(
    bus: can.BusABC, motor_ids: Sequence[int], limits: MitLimits, *, reply_timeout_s: float
) -> list[Motor]:
    """The motors with these ids on ``bus`` (left first). Every model of
    :data:`~controller.hardware.motor_models.MOTOR_MODELS` speaks MIT mode, so one driver
    serves them all; its ranges come in ``limits``."""
    return [
        AK80Driver(bus, motor_id, limits, reply_timeout_s=reply_timeout_s) for motor_id in motor_ids
    ]


def motors_from_config(bus: can.BusABC, motors: MotorsConfig) -> list[Motor]:
    """The two hip motors ``[motors]`` describes, on ``bus``."""
    return make_motors(bus, motors.ids, motors.limits(), reply_timeout_s=motors.reply_timeout_s)
