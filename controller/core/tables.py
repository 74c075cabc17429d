"""The code base's small tables: heel-strike sources and devices, each declared once.

Config validation, the database, the API schema and the CLI's choices all derive from
these; adding a source or a device is one row here (and the code that implements it).
The walking tasks have their own table (:mod:`controller.core.tasks`), the replay methods
their registry (:mod:`controller.adaptation.replay`).

Imports nothing from the code base, so every layer can use it.
"""

from __future__ import annotations

import enum
from typing import Final


class HeelStrikeSource(enum.StrEnum):
    """Where gait events (heel strikes) come from.

    The value (``force-plate``) is the canonical spelling: the CLI's, the API's and the
    one the database stores. TOML keys use underscores, so ``[heel_strikes] source``
    spells it :attr:`config_name` (``force_plate``); :meth:`parse` accepts both.
    """

    #: A force-plate treadmill bridge's heel-strike events.
    FORCE_PLATE = "force-plate"
    #: A heel switch (FSR insole) per foot: contact-on edges.
    FOOTSWITCH = "footswitch"
    #: The hip encoders alone (the loop's causal detectors).
    KINEMATIC = "kinematic"

    @property
    def config_name(self) -> str:
        """The TOML spelling (``[heel_strikes] source``): underscores for dashes."""
        return self.value.replace("-", "_")

    @classmethod
    def parse(cls, text: str) -> HeelStrikeSource:
        """Accept both spellings (``force_plate`` in TOML, ``force-plate`` on the CLI)."""
        try:
            return cls(text.replace("_", "-"))
        except ValueError:
            msg = f"heel-strike source must be one of {', '.join(HEEL_STRIKE_NAMES)}, got {text!r}"
            raise ValueError(msg) from None


#: The sources' canonical names, in table order (CLI, API and database choices).
HEEL_STRIKE_NAMES: Final[tuple[str, ...]] = tuple(s.value for s in HeelStrikeSource)
#: The names ``[heel_strikes] source`` accepts (the TOML spelling).
HEEL_STRIKE_CONFIG_NAMES: Final[tuple[str, ...]] = tuple(s.config_name for s in HeelStrikeSource)
#: An offline-evaluation source only: ``kinematic`` with the heel-strike offset fitted
#: per patient and side on a short first-visit walk against a footswitch
#: (:func:`controller.control.gait_events.fit_heel_strike_offset`).
KINEMATIC_CALIBRATED: Final = "kinematic-calibrated"
#: What the offline evaluation (``hipexo evaluate``/``sweep``) accepts.
EVALUATION_HEEL_STRIKE_NAMES: Final[tuple[str, ...]] = (*HEEL_STRIKE_NAMES, KINEMATIC_CALIBRATED)


#: The exoskeletons a runtime can drive, as ``device = ...`` names them (python-can's
#: backend names): name -> (module, class) of its :class:`controller.runtime.devices.DeviceLink`,
#: imported only when that device is chosen (so ``device = "can"`` never loads the
#: simulator).
DEVICES: Final[dict[str, tuple[str, str]]] = {
    "sim": ("controller.sim.link", "SimLink"),
    "can": ("controller.runtime.devices", "CanLink"),
}
#: Device names in table order, for choices and validation messages.
DEVICE_NAMES: Final[tuple[str, ...]] = tuple(DEVICES)
