"""The simulated exoskeleton as a runtime device (``device = "sim"``).

Each trial (and each bring-up step: zeroing, the direction check) gets a fresh simulated
device process - the continuous device of ``hipexo sim-device``: the patient stands until
the controller enables both motors, then walks the trial's task (generated in 2-minute
chunks, so a trial of any length never runs out) - reached over socketcand on 127.0.0.1
exactly as a lab reaches ``hipexo sim-device``. Starting a Python process and importing
NumPy, SciPy and python-can takes about a second on a small computer, so device
processes are spawned ahead (two kept waiting) and wait for their trial on a queue: a
start then costs one chunk of simulation and opening a port.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import queue
import threading
from dataclasses import dataclass
from multiprocessing.context import BaseContext
from typing import Any

from controller.core.config import CanConfig, Config
from controller.core.messages import TrialPlan
from controller.runtime.devices import Connection, DeviceStatus, DeviceUnavailable
from controller.runtime.workers import (
    NotReady,
    SharedFlag,
    WorkerProcess,
    ignore_stop_signals,
    watch_parent,
)
from controller.sim.device import DeviceSpec, serve_forever

log = logging.getLogger(__name__)

READY_TIMEOUT_S = 30.0
#: Device processes kept waiting for their trial.
SPARES = 2


def _warm_main(
    specs: Any,
    ready: Any,
    events: Any,
    shutdown: Any,
    parent_pid: int,
    rt: tuple[str, int] | None = None,
    commands: Any | None = None,
) -> None:
    """Wait (imports paid) for the trial's spec, then be the device until shutdown.

    ``rt`` (policy, priority): the loop's. The device stands in for motor firmware that
    never starves, so it runs real-time too, one priority below the loop and not pinned:
    the loop's core is the loop's. Else its watchdog trips would measure the simulator,
    not the loop; and at the loop's own priority, a device computing its next stretch of
    walking on the loop's core kept the loop waiting (SCHED_FIFO does not preempt at
    equal priority) past the motors' 50 ms watchdog."""
    ignore_stop_signals()  # the runtime decides when we stop
    if rt is not None:
        from controller.runtime.realtime import apply_scheduling

        apply_scheduling(rt[0], max(1, rt[1] - 1), cpu=None)
    watch_parent(parent_pid, shutdown, 0.1)  # ends the device with the runtime's process
    while not shutdown.is_set():
        try:
            spec = specs.get(timeout=0.2)
        except queue.Empty:
            continue
        if spec is None:
            return
        try:
            summary = serve_forever(spec, shutdown, ready, events, commands=commands)
        except Exception as exc:
            ready.put({"kind": "error", "error": f"{type(exc).__name__}: {exc}"})
            return
        summary["kind"] = "device_summary"
        events.put(summary)
        return


@dataclass
class _Warm:
    process: WorkerProcess
    specs: Any
    ready: Any
    events: Any
    shutdown: Any
    #: Live patient actions for the device (``(kind, speed_mps)``).
    commands: Any


class SimLink:
    kind = "sim"

    def __init__(self, cfg: Config, ctx: BaseContext | None = None) -> None:
        self.cfg = cfg
        self.ctx = ctx or multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._spares: list[_Warm] = []
        self._active: _Warm | None = None
        #: Events of the active device taken while its trial runs (see watchdog_trips).
        self._taken: list[dict[str, Any]] = []
        self._events_lock = threading.Lock()

    def _spawn(self) -> _Warm:
        ctx = self.ctx
        specs, ready, events = ctx.Queue(maxsize=1), ctx.Queue(), ctx.Queue()
        shutdown = SharedFlag(ctx)  # takes no lock a killed device could leave held
        commands = ctx.Queue(maxsize=8)
        rt = (self.cfg.control.rt_policy, self.cfg.control.rt_priority)
        args = (specs, ready, events, shutdown, os.getpid(), rt, commands)
        process = WorkerProcess(ctx, _warm_main, args, "hipexo-sim-device").start()
        return _Warm(process, specs, ready, events, shutdown, commands)

    def open(self) -> None:
        """Keep SPARES processes waiting (two: one trial right after another still finds
        one whose imports are done)."""
        with self._lock:
            self._spares = [w for w in self._spares if w.process.is_alive()]
            while len(self._spares) < SPARES:
                self._spares.append(self._spawn())

    def status(self) -> DeviceStatus:
        return DeviceStatus(self.kind, True, None)

    def standing_deg(self, subject_code: str, subject_seed: int) -> None:
        return None  # read through the bus, as on a lab's device

    def prepare(self, plan: TrialPlan) -> Connection:
        spec = DeviceSpec(
            population=plan.population,
            subject_seed=plan.subject_seed,
            task=plan.spec.task.value,
            speed_mps=plan.spec.speed_mps,
            duration_s=plan.duration_s,
            seed=plan.seed,
            incline_deg=plan.spec.incline_deg,
            donning=plan.donning,
            motor_limits=self.cfg.motors.limits(),
            # The belt's speed changes are the runtime's (it changes the assistance's
            # speed with the belt and tells the device): the device does the rest.
            events=tuple(e for e in self.cfg.sim.trial_events() if e.kind != "speed"),
        )
        with self._lock:
            alive = [w for w in self._spares if w.process.is_alive()]
            warm = alive.pop(0) if alive else None
            self._spares = alive
        if warm is None:
            warm = self._spawn()
        warm.specs.put(spec)
        self.open()  # a replacement, spawned while this trial walks
        try:
            msg = warm.process.wait_for(warm.ready, READY_TIMEOUT_S, 0.05)
        except NotReady:
            self._stop(warm)
            raise DeviceUnavailable("the simulated exoskeleton did not start") from None
        if msg.get("kind") != "ready":
            self._stop(warm)
            raise DeviceUnavailable(f"the simulated exoskeleton failed: {msg.get('error')}")
        with self._events_lock:
            self._active, self._taken = warm, []
        bus = CanConfig(
            "socketcand", spec.channel, options={"host": spec.host, "port": int(msg["port"])}
        )
        # The device process ends with the trial: its bus is not kept between trials.
        return Connection(bus, has_truth=True, outlives_trial=False)

    def patient(self, kind: str, speed_mps: float = 0.0) -> bool:
        """Make the simulated patient of the running trial stop, walk on, trip, or walk at
        a new belt speed, now (never waits); False if no trial's device runs."""
        with self._events_lock:
            warm = self._active
        if warm is None:
            return False
        try:
            warm.commands.put_nowait((kind, float(speed_mps)))
        except Exception:  # queue.Full, or closed with its process
            return False
        return True

    def watchdog_trips(self) -> list[dict[str, Any]]:
        """The active device's motor watchdog trips so far (never waits)."""
        with self._events_lock:
            warm = self._active
            if warm is not None:
                with contextlib.suppress(Exception):  # queue.Empty, or closed with its process
                    while True:
                        self._taken.append(warm.events.get_nowait())
            return [e for e in self._taken if e.get("kind") == "watchdog_timeout"]

    def finish(self) -> dict[str, Any]:
        with self._events_lock:
            warm, self._active = self._active, None
            events, self._taken = self._taken, []
        if warm is not None:
            self._stop(warm)
            while True:
                try:
                    events.append(warm.events.get(timeout=0.1))
                except Exception:  # queue.Empty, or closed with its process
                    break
        return {
            "watchdog_timeouts": [e for e in events if e.get("kind") == "watchdog_timeout"],
            "summary": next((e for e in events if e.get("kind") == "device_summary"), None),
        }

    @staticmethod
    def _stop(warm: _Warm) -> None:
        warm.process.stop(warm.shutdown, 5.0, grace_s=2.0)

    def close(self) -> None:
        with self._lock:
            spares, self._spares = self._spares, []
        for w in [*spares, self._active]:
            if w is not None:
                self._stop(w)
        self._active = None
