"""The runtime's relay threads: what they forward, between which queues.

- :class:`AdaptationRelay` - the controller's adaptation queues (``jobs`` out,
  ``results`` in) stay valid for a controller process's life, while the adaptation
  process behind them may be replaced (a dead one is restarted on fresh queues). Two
  threads forward, woken by data (no polling interval): jobs to whichever adaptation
  process is current (:meth:`AdaptationRelay.run_jobs`), head updates back and snapshot
  replies to whoever asked (:meth:`AdaptationRelay.run_results`). Every put is
  ``put_nowait``: a job is dropped while adaptation is behind or restarting. Each
  stamps what it passes on (``AdaptationJob.t_relayed_s``,
  ``UpdateStages.result_relayed_s``: the update's stages), and both run at
  ``SCHED_FIFO`` ``priority`` where granted (one below the adaptation process): at
  normal priority a CPU hog or the server's own load held an update here for tens of
  ms; the queue feeders they start inherit it.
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
from dataclasses import replace
from multiprocessing.context import BaseContext
from typing import Any, Protocol

from controller.core.faults import FaultKind, RuntimeFault
from controller.core.messages import AdaptationJob, HeadUpdate, SnapshotReply, TelemetryBatch
from controller.runtime import realtime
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
    """Controller <-> the current adaptation process (see the module docstring)."""

    def __init__(
        self,
        ctx: BaseContext,
        closing: threading.Event,
        on_snapshot: Callable[[SnapshotReply], None],
        priority: int | None = None,
    ) -> None:
        self._ctx, self._closing, self._on_snapshot = ctx, closing, on_snapshot
        #: SCHED_FIFO priority of the relay threads (None: they stay at normal priority).
        self.priority = priority
        self._lock = threading.Lock()
        #: The controller's queues (see :meth:`renew`).
        self.jobs: Any = ctx.Queue(maxsize=8)
        self.results: Any = ctx.Queue(maxsize=64)
        #: The current adaptation process's queues: control, jobs, results, replies.
        self._ad: dict[str, Any] = {}
        #: Snapshot replies, for whoever asked (:meth:`take_reply`).
        self.snapshot_replies: queue.Queue[SnapshotReply] = queue.Queue()

    def renew(self) -> None:
        """Fresh controller queues, for a replacement controller process (a killed one
        may have died holding a queue's lock)."""
        self.jobs, self.results = self._ctx.Queue(maxsize=8), self._ctx.Queue(maxsize=64)

    def attach(self, control: Any, jobs: Any, results: Any, replies: Any) -> None:
        """The queues of the adaptation process that is current from now on."""
        with self._lock:
            self._ad = {"control": control, "jobs": jobs, "results": results, "replies": replies}

    def control(self) -> Any | None:
        """The current adaptation process's command queue (None: none started)."""
        with self._lock:
            return self._ad.get("control")

    def forget_replies(self) -> None:
        with contextlib.suppress(queue.Empty):
            while True:
                self.snapshot_replies.get_nowait()

    def _raise(self) -> None:
        if self.priority is not None:
            realtime.promote_above(self.priority - 1)

    def run_jobs(self) -> None:
        """Controller -> adaptation, woken by data (no polling interval)."""
        self._raise()
        while not self._closing.is_set():
            try:
                job = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):
                return
            if not isinstance(job, AdaptationJob):
                continue
            with self._lock:
                target = self._ad.get("jobs")
            if target is not None:
                with contextlib.suppress(queue.Full):
                    target.put_nowait(
                        replace(job, t_relayed_s=time.monotonic())
                    )  # dropped if adaptation is behind or restarting

    def run_results(self) -> None:
        """Adaptation -> controller (and snapshot replies to whoever asked)."""
        self._raise()
        while not self._closing.is_set():
            with self._lock:
                results, replies = self._ad.get("results"), self._ad.get("replies")
            if results is None:
                time.sleep(0.05)
                continue
            try:
                msg = results.get(timeout=0.1)
            except queue.Empty:
                msg = None
            except (EOFError, OSError, ValueError):
                time.sleep(0.05)
                continue
            if isinstance(msg, HeadUpdate):
                if msg.stages is not None:
                    stamped = replace(msg.stages, result_relayed_s=time.monotonic())
                    msg = replace(msg, stages=stamped)
                with contextlib.suppress(queue.Full):
                    self.results.put_nowait(msg)
            if replies is None:
                continue
            with contextlib.suppress(queue.Empty, EOFError, OSError, ValueError):
                while True:
                    reply = replies.get_nowait()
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
