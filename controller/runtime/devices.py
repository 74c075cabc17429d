"""The exoskeleton a runtime drives, chosen by name from the config (``device = ...``).

Like python-can's interface table, :data:`controller.core.tables.DEVICES` maps a name to the
module and class that implement it (the one device table: config validation and the
CLI's choices derive from it), imported only when that device is chosen: with
``device = "can"`` nothing of the simulator is imported in any process.

A :class:`DeviceLink` lives in the runtime's (supervising) process. Before each trial it
says how the controller process reaches the bus (a :class:`CanConfig`, picklable); the
controller process opens the bus itself. For the simulated exoskeleton the link also
runs the simulated patient in a process of its own, spawned ahead of the trial so that a
start does not wait for interpreter start-up.

- ``"sim"`` -> :class:`controller.sim.link.SimLink`: a simulated exoskeleton per trial
  (patient, two AK80-9 motors, force plate, footswitches, truth) behind socketcand on
  127.0.0.1.
- ``"can"`` -> :class:`CanLink`: the bus named in ``[can]`` (socketcan ``can0`` on a
  Jetson, or socketcand to ``hipexo sim-device``).
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass
from typing import Any, Final, Protocol

from controller.core.config import CanConfig, Config
from controller.core.messages import TrialPlan
from controller.core.tables import DEVICES

#: While no trial (or bring-up step) uses the bus, :class:`CanLink` looks for it this
#: often, so the page offers Start trial again within seconds of a device coming back
#: (and shows a device that went away as unavailable).
PROBE_EVERY_S: Final = 2.0


def describe_bus(bus: CanConfig) -> str:
    """A bus as a person names it: ``socketcan channel can0``."""
    return f"{bus.interface} channel {bus.channel}"


@dataclass(frozen=True)
class DeviceStatus:
    kind: str
    available: bool
    reason: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "available": self.available, "reason": self.reason}


@dataclass(frozen=True)
class Connection:
    """What a prepared trial hands to the controller process."""

    bus: CanConfig
    #: Whether truth frames (simulation only) are on the bus.
    has_truth: bool
    #: The simulated patient's standing hip angles (deg), for zeroing in simulation.
    standing_deg: tuple[float, float] | None = None
    #: Whether the bus is still there after the trial (a lab's bus), so the controller
    #: process keeps it open and its motors asked between trials; False for a device
    #: that ends with its trial (the simulated exoskeleton), whose kept socket would only
    #: fail with EPIPE once the device has gone.
    outlives_trial: bool = True


class DeviceLink(Protocol):
    kind: str

    def open(self) -> None:
        """Get ready for trials (spawn what can be spawned ahead); never raises."""

    def status(self) -> DeviceStatus: ...

    def prepare(self, plan: TrialPlan) -> Connection:
        """Make the device ready for ``plan``; raises :class:`DeviceUnavailable`."""

    def standing_deg(self, subject_code: str, subject_seed: int) -> tuple[float, float] | None:
        """Raw hip angles of the patient standing, where the device can say (simulation)."""

    def finish(self) -> dict[str, Any]:
        """After a trial: release per-trial resources; a report for the summary."""

    def close(self) -> None: ...


class DeviceUnavailable(RuntimeError):
    """The device cannot be reached; the message names it and how to bring it up."""


class CanLink:
    """A real CAN bus (or socketcand to ``hipexo sim-device``), named in ``[can]``."""

    kind = "can"

    def __init__(self, cfg: Config, *, probe_every_s: float = PROBE_EVERY_S) -> None:
        self.cfg = cfg
        self.bus = cfg.can
        self.probe_every_s = probe_every_s
        self._last_error: str | None = "the bus has not been looked for yet"
        #: Set while a trial or a bring-up step has the bus (between prepare and finish).
        self._in_use = threading.Event()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._prober: threading.Thread | None = None

    def open(self) -> None:
        """Look for the bus in the background now and every ``probe_every_s`` while no
        trial uses it: the page shows whether it is there."""
        if self._prober is None:
            self._prober = threading.Thread(target=self._probe_loop, name="can-probe", daemon=True)
            self._prober.start()

    def _probe_loop(self) -> None:
        while not self._closed.is_set():
            if not self._in_use.is_set():
                self.probe()
            self._wake.wait(self.probe_every_s)
            self._wake.clear()

    def status(self) -> DeviceStatus:
        return DeviceStatus(self.kind, self._last_error is None, self._last_error)

    def probe(self, timeout_s: float = 5.0) -> DeviceStatus:
        """Open and close the bus once: is it there at all?"""
        from controller.hardware.bringup import open_bus

        try:
            bus = open_bus(self.cfg.can, timeout_s=timeout_s)
        except Exception as exc:  # any failure to open is "unavailable", with its reason
            self._last_error = str(exc)
        else:
            bus.shutdown()
            self._last_error = None
        return self.status()

    def prepare(self, plan: TrialPlan) -> Connection:
        self._in_use.set()
        status = self.probe()
        if not status.available:
            self.finish()
            raise DeviceUnavailable(status.reason or f"{describe_bus(self.bus)} is not there")
        return Connection(self.bus, has_truth=False)

    def standing_deg(self, subject_code: str, subject_seed: int) -> tuple[float, float] | None:
        return None

    def finish(self) -> dict[str, Any]:
        """The bus is free again: look for it at once (a trial that lost it shows the
        device as unavailable right after), then every ``probe_every_s``."""
        self._in_use.clear()
        self._wake.set()
        return {}

    def close(self) -> None:
        self._closed.set()
        self._wake.set()


def make_device(cfg: Config) -> DeviceLink:
    """The device link named by ``cfg.device``."""
    try:
        module_name, class_name = DEVICES[cfg.device]
    except KeyError:
        raise ValueError(
            f"device must be one of {', '.join(DEVICES)}, got {cfg.device!r}"
        ) from None
    cls = getattr(importlib.import_module(module_name), class_name)
    link: DeviceLink = cls(cfg)
    return link
