"""The runtime's relay threads: what they forward, between which queues.

- :class:`AdaptationRelay` - the current adaptation process's control and reply queues
  (a dead one is restarted on fresh queues): its snapshot replies to whoever asked
  (:meth:`AdaptationRelay.run_replies`, woken by data). Jobs and head updates do not
  pass here: they go straight between the controller and adaptation processes
  (:mod:`controller.runtime.adaptation_link`; through this process, the server's, an
  update waited for its interpreter at each hop: 3.2 s under 200 parallel status
  requests).
- :class:`TelemetryRelay` - the controller's telemetry batches of the current trial into
  the runtime's bounded history and its consumer; a gap in the controller's commands
  (seen in a batch's loop health) is raised in the runtime's faults when it happens.
- :func:`relay_canary` - the canary's batches into the current trial's monitor.

The E-STOP needs no relay here: it is a flag shared with the controller process, whose
own E-STOP thread (``controller_process._relay_estop``) zeroes the motors.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from controller.core.faults import FaultKind, RuntimeFault
from controller.core.messages import SnapshotReply, TelemetryBatch
from controller.runtime.canary import CanaryMonitor, CanaryProcess

log = logging.getLogger(__name__)

#: At most one watchdog-trip (or command-gap) banner per trial this often (a loaded host
#: trips often).
TRIP_BANNER_EVERY_S = 10.0


def receive(q: Any, timeout_s: float) -> Any | None:
    """The next message on ``q`` within ``timeout_s``; None if none came, or if the queue
    broke (its process died: then after a pause, so that a broken queue is not spun on)."""
    try:
        return q.get(timeout=timeout_s)
    except queue.Empty:
        return None
    except (EOFError, OSError, ValueError):
        time.sleep(0.05)
        return None


class AdaptationRelay:
    """The current adaptation process's control and replies (see the module docstring)."""

    def __init__(
        self, closing: threading.Event, on_snapshot: Callable[[SnapshotReply], None]
    ) -> None:
        self._closing, self._on_snapshot = closing, on_snapshot
        self._lock = threading.Lock()
        #: The current adaptation process's queues: control, replies.
        self._ad: dict[str, Any] = {}
        #: Snapshot replies, for whoever asked (:meth:`take_reply`).
        self.snapshot_replies: queue.Queue[SnapshotReply] = queue.Queue()

    def attach(self, control: Any, replies: Any) -> None:
        """The queues of the adaptation process that is current from now on."""
        with self._lock:
            self._ad = {"control": control, "replies": replies}

    def control(self) -> Any | None:
        """The current adaptation process's command queue (None: none started)."""
        with self._lock:
            return self._ad.get("control")

    def forget_replies(self) -> None:
        with contextlib.suppress(queue.Empty):
            while True:
                self.snapshot_replies.get_nowait()

    def run_replies(self) -> None:
        """Snapshot replies of the current adaptation process to whoever asked."""
        while not self._closing.is_set():
            with self._lock:
                replies = self._ad.get("replies")
            if replies is None:
                time.sleep(0.05)
                continue
            reply = receive(replies, 0.1)
            if isinstance(reply, SnapshotReply):
                self._on_snapshot(reply)
                self.snapshot_replies.put(reply)


class _StallTrial(Protocol):
    @property
    def plan(self) -> Any: ...

    loop_stalls_seen: int
    stall_banner_at: float


class TelemetryRelay:
    """The controller's telemetry of the current trial into ``history`` and
    ``consumer`` (see the module docstring); ``source`` is set per controller process."""

    def __init__(
        self,
        closing: threading.Event,
        current_trial: Callable[[], _StallTrial | None],
        history: deque[TelemetryBatch],
        faults: deque[RuntimeFault],
        consumer: Callable[[TelemetryBatch], None] | None,
    ) -> None:
        self._closing, self._current_trial = closing, current_trial
        self.history, self.faults, self.consumer = history, faults, consumer
        #: The current controller process's telemetry queue (None: none started yet).
        self.source: Any = None

    def note_stalls(self, trial: _StallTrial, batch: TelemetryBatch) -> None:
        """A gap in the controller's commands (seen in its loop health): raised in
        ``faults`` when it happens (at most once per :data:`TRIP_BANNER_EVERY_S`)."""
        n = batch.loop.stalls
        if n <= trial.loop_stalls_seen:
            return
        trial.loop_stalls_seen = n
        now = time.monotonic()
        if now - trial.stall_banner_at < TRIP_BANNER_EVERY_S:
            return
        trial.stall_banner_at = now
        self.faults.append(
            RuntimeFault(
                FaultKind.COMMAND_GAP,
                f"the controller's commands stopped during trial {trial.plan.trial_id} "
                f"({n} gap(s), longest {batch.loop.longest_stall_ms:.0f} ms): the motors' "
                "watchdog zeroed torque, which faded in again from zero",
                trial.plan.trial_id,
            )
        )

    def run(self) -> None:
        while not self._closing.is_set():
            q = self.source
            if q is None:
                time.sleep(0.05)
                continue
            batch = receive(q, 0.1)
            if not isinstance(batch, TelemetryBatch):
                continue
            trial = self._current_trial()
            if trial is None or trial.plan.trial_id != batch.trial_id:
                continue  # a batch of a trial that has ended
            self.note_stalls(trial, batch)
            self.history.append(batch)
            if self.consumer is not None:
                try:
                    self.consumer(batch)
                except Exception:
                    log.exception("telemetry consumer failed")


def relay_canary(
    closing: threading.Event,
    current: Callable[[], tuple[CanaryProcess | None, CanaryMonitor | None]],
) -> None:
    """The canary's batches (every 0.2 s) into the current trial's monitor, if any;
    ends at once when there is no canary."""
    while not closing.wait(0.2):
        canary, monitor = current()
        if canary is None:
            return
        for item in canary.take():
            if monitor is not None:
                monitor.add(item)
