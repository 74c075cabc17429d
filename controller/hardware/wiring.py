"""How the two hip motors are wired and ranged, from ``[motors]`` in config.

Shared by :class:`controller.exo.CanExoskeleton` (the 100 Hz path) and
:mod:`controller.hardware.bringup` (which must stay light: ``hipexo hw check`` imports
neither the estimator nor torch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from controller.config import MotorsConfig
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
