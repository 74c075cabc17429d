"""A python-can ``virtual`` bus with simulated AK80-9 motors on it, for hardware-path tests.

The controller's end (:attr:`SimRig.bus`) is what bring-up and ``CanExoskeleton`` get;
the motors answer on their own bus object, served on a thread, and a "patient" thread
steps each motor's :class:`PendulumLoad` so torque pulses move the joints.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import can

from controller.sim.sim_motor import PendulumLoad, SimulatedAK80, SimulatedMotorBus

_channels = itertools.count()


class SimRig:
    def __init__(self, motor_ids: tuple[int, ...] = (1, 2), **motor_options: Any) -> None:
        channel = f"hw-rig-{next(_channels)}"
        self.motor_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        #: Every frame the controller sent, as the motors' side saw it (a third node).
        self.tap = can.Bus(interface="virtual", channel=channel)
        per_motor = motor_options.pop("per_motor", {})
        self.motors = [
            SimulatedAK80(
                self.motor_bus,
                motor_id,
                load=PendulumLoad(),
                **{**motor_options, **per_motor.get(motor_id, {})},
            )
            for motor_id in motor_ids
        ]
        self.server = SimulatedMotorBus(self.motor_bus, self.motors)
        self.server.start()
        self._stop = threading.Event()
        self._patient = threading.Thread(target=self._walk, name="sim-ak80-patient", daemon=True)
        self._patient.start()

    def _walk(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(0.002):
            now = time.monotonic()
            for motor in self.motors:
                motor.step_load(now - last)
            last = now

    def sent(self) -> list[can.Message]:
        """Frames the controller sent since the last call (replies filtered out)."""
        out = []
        while (msg := self.tap.recv(timeout=0.0)) is not None:
            if msg.arbitration_id != 0 and not msg.is_error_frame:
                out.append(msg)
        return out

    def inject(self, msg: can.Message) -> None:
        """Put a frame on the bus as another node would (e.g. an error frame)."""
        self.motor_bus.send(msg)

    def close(self) -> None:
        self._stop.set()
        self._patient.join()
        self.server.stop()
        for bus in (self.bus, self.motor_bus, self.tap):
            bus.shutdown()
