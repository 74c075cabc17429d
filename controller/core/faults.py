"""What went wrong, typed: one enum of fault kinds, and the fault as the runtime raises it.

A trial's own fault (the loop's ``why``: a lost bus, a full disk, a stall, the E-STOP) ends
the trial and comes back with its result; the runtime's process faults (a controller that
exited or hung, an adaptation process that exited, motor watchdog trips, gaps in the
commands) are raised in :attr:`controller.runtime.runtime.Runtime.faults` when they happen, for the
clinic's banner. Both are routed by :class:`FaultKind`, never by matching their text.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field


class FaultKind(enum.StrEnum):
    """Every kind of fault the runtime and the loop raise; the value is what is stored."""

    ESTOP = "e-stop"
    #: The CAN bus went away (a send failed, the adapter vanished).
    BUS_LOST = "bus_lost"
    #: A motor reported or showed a fault (silent, over temperature, error frames).
    MOTOR = "motor"
    #: An encoder's input was unusable for longer than the loop tolerates.
    ENCODER = "encoder"
    #: A frame on a sensor's id that is not a valid sensor frame.
    SENSOR = "sensor"
    #: The loop's commands stopped for longer than ``[control] stall_fault_s``.
    CONTROLLER_STALL = "controller_stall"
    #: The recording could not be written (disk full, I/O error).
    STORAGE = "storage"
    #: The loop did not sleep for its runaway limit: zero torque latched.
    RUNAWAY = "runaway"
    #: The controller process stopped answering and was killed.
    CONTROLLER_HUNG = "controller_hung"
    #: The controller's supervisor (the server, ``hipexo trial``) stopped beating for
    #: longer than ``[control] supervisor_timeout_s``: torque faded, the trial ended.
    SUPERVISOR_LOST = "supervisor_lost"
    #: The controller process exited by itself.
    CONTROLLER_EXITED = "controller_exited"
    #: The adaptation process exited (it is started again; the trial goes on).
    ADAPTATION_EXITED = "adaptation_exited"
    #: A motor's watchdog zeroed its torque (no command within its timeout).
    MOTOR_WATCHDOG = "motor_watchdog"
    #: Gaps in the controller's commands (the torque faded in again from zero).
    COMMAND_GAP = "command_gap"
    #: A trial ended faulted (the banner of a trial's own fault, reported with its result).
    TRIAL_FAULTED = "trial_faulted"
    #: Anything the runtime cannot name more precisely.
    OTHER = "other"

    @classmethod
    def of_bus(cls, token: str) -> FaultKind:
        """The kind of a bus fault, by its :class:`~controller.hardware.bus_faults.BusFault`
        value (the exoskeleton reports ``"<value>: <detail>"``)."""
        return _BUS.get(token, cls.MOTOR)


#: Bus faults by their value; every other one is about a motor.
_BUS = {
    "bus_off": FaultKind.BUS_LOST,
    "controller_passive": FaultKind.BUS_LOST,
    "no_ack": FaultKind.BUS_LOST,
    "send_failed": FaultKind.BUS_LOST,
    "receive_failed": FaultKind.BUS_LOST,
    "bus_lost": FaultKind.BUS_LOST,
    "malformed_sensor_frame": FaultKind.SENSOR,
}


@dataclass(frozen=True)
class RuntimeFault:
    """One fault as the runtime raises it: its kind, the sentence shown, the trial it
    happened in (None between trials) and when (wall-clock seconds)."""

    kind: FaultKind
    message: str
    trial_id: int | None = None
    at: float = field(default_factory=time.time)

    @property
    def with_its_trial(self) -> bool:
        """Reported with its trial's result (the clinic shows it from there)."""
        return self.kind is FaultKind.TRIAL_FAULTED
