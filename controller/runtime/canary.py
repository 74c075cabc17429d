"""The canary: a bare 100 Hz absolute-deadline loop that tells the loop's misses from the host's.

A control loop's missed deadline has two possible causes: the loop itself (too much
work in a tick, a blocking call) or the host (the scheduler, another process, an
interrupt storm) stalling everything. A figure of the host taken at another moment
cannot separate them. The canary does nothing but wake at ``t0 + k * period`` and note
how late it woke, in its own process, in the same seconds as the loop; every process
here reads ``time.monotonic`` (CLOCK_MONOTONIC, one clock for the whole machine on
Linux), so the two timelines line up.

- :func:`run_canary` - the canary's body: ``run_canary(stop_event, out, ...)``, run as a
  process (:class:`CanaryProcess`) or a thread. Every ``batch_ticks`` ticks it offers a
  :class:`CanaryBatch` (deadlines and lateness) to ``out`` with ``put_nowait`` - a full
  queue drops the batch and counts it, the canary never waits on its reader - and ends
  with a :class:`CanaryEnd`.
- :class:`DeadlineWaiter` - sleep to just before the deadline, then spin on the clock
  for the rest. ``time.sleep`` overshoots by ~0.2 ms (p50) on this host, so spinning the
  last ``spin_s`` removes most of the lateness at a CPU cost it measures (``spin_share``:
  the fraction of wall time spent spinning, i.e. of one core).
- :func:`judge_misses` / :class:`CanaryMonitor` - given the canary's per-tick lateness
  with timestamps and the loop's missed deadlines with timestamps: the canary's
  ``lateness_ms.{p50,p99,max}`` and ``missed_unexplained``, the loop's misses at ticks
  where the canary was on time. The monitor does the same from batches as they arrive,
  in bounded memory (a 4 h trial is 1.44 M canary ticks).

When is a miss explained by the host? The loop's tick with deadline D misses when it
ends after D + period. The canary was held up from its deadline d to its wake d + late;
if it was late by more than ``late_ms`` and that interval overlaps
[D - margin, D + period + margin], the host stalled in that tick and the miss is
explained. ``margin`` defaults to one canary period: the canary looks at the host once
a period, so a stall that delayed the loop can end up to a period before the canary
next wakes. ``late_ms`` defaults to 1 ms, twice the bare loop's idle p99 measured on
this host (0.54 ms); beyond it the host was not idle. A miss with no canary tick within
the margin (canary not running, or its batch dropped) is neither: it is
``missed_unjudged``.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import queue
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controller.control.stats import StreamingHistogram
from controller.runtime.workers import (
    SharedFlag,
    WorkerProcess,
    ignore_stop_signals,
    watch_parent,
)

FloatArray = NDArray[np.float64]
Clock = Callable[[], float]
PERIOD_S = 0.01
#: Lateness above which the canary saw the host disturbed (module doc).
LATE_MS = 1.0


class Event(Protocol):
    def is_set(self) -> bool: ...


class Outbox(Protocol):
    def put_nowait(self, item: Any) -> None: ...


@dataclass(frozen=True)
class CanaryBatch:
    """Consecutive canary ticks: deadline (monotonic s) and how late the wake-up was (s)."""

    deadline_s: FloatArray
    lateness_s: FloatArray


@dataclass(frozen=True)
class CanaryEnd:
    """The canary's last message."""

    ticks: int
    skipped: int  # deadlines passed over after a wake-up later than a period
    dropped_batches: int  # batches the full queue refused
    wall_s: float
    spin_s: float  # wall time spent spinning on the clock
    cpu_s: float  # CPU time of the canary (process or thread), from ``cpu_clock``
    period_s: float
    spin_margin_s: float
    #: What the kernel granted the canary (controller.runtime.realtime.Scheduling.as_dict).
    scheduling: dict[str, Any] | None = None

    @property
    def spin_share(self) -> float:
        """Fraction of one core spent spinning."""
        return self.spin_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def cpu_share(self) -> float:
        """Fraction of one core the canary used in all (spinning and the rest)."""
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


class DeadlineWaiter:
    """Wait for an absolute deadline: sleep until ``spin_s`` before it, spin the rest.

    ``spin_s = 0`` is a plain sleep. :meth:`wait_until` returns the clock reading at
    which it returned (>= the deadline, unless the deadline had already passed).
    """

    def __init__(
        self,
        spin_s: float = 0.0005,
        clock: Clock = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(spin_s) and 0.0 <= spin_s < 1.0):
            raise ValueError(f"spin_s must be within [0, 1) s, got {spin_s!r}")
        self.spin_s, self.clock, self.sleep = spin_s, clock, sleep
        self.spun_s = 0.0
        self.waits = 0
        #: Called each time the waiter gives up the core (the runaway guard's heartbeat).
        self.on_sleep: Callable[[], None] | None = None

    def wait_until(self, deadline_s: float) -> float:
        self.waits += 1
        now = self.clock()
        ahead = deadline_s - now - self.spin_s
        if ahead > 0:
            self.sleep(ahead)
            if self.on_sleep is not None:
                self.on_sleep()
            now = self.clock()
        if now < deadline_s:
            start = now
            while now < deadline_s:
                now = self.clock()
            self.spun_s += now - start
        return now

    def spin_share(self, elapsed_s: float) -> float:
        """Fraction of ``elapsed_s`` (of one core) spent spinning."""
        return self.spun_s / elapsed_s if elapsed_s > 0 else 0.0


def run_canary(
    stop_event: Event,
    out: Outbox,
    period_s: float = PERIOD_S,
    spin_s: float = 0.0,
    batch_ticks: int = 100,
    max_ticks: int | None = None,
    clock: Clock = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    cpu_clock: Clock = time.process_time,
    ready: Any | None = None,
    scheduling: dict[str, Any] | None = None,
) -> CanaryEnd:
    """Wake at ``t0 + k * period_s`` until ``stop_event`` is set (or ``max_ticks``);
    offer the lateness of every wake-up to ``out`` in batches. Like the control loop,
    a wake-up later than a period re-anchors to the next deadline instead of firing a
    burst of catch-up ticks (the passed-over deadlines are counted as ``skipped``).
    ``ready`` (an Event) is set just before the first tick."""
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period_s must be > 0, got {period_s!r}")
    if batch_ticks < 1:
        raise ValueError(f"batch_ticks must be >= 1, got {batch_ticks!r}")
    waiter = DeadlineWaiter(spin_s, clock, sleep)
    deadlines = np.empty(batch_ticks)
    lateness = np.empty(batch_ticks)
    n = ticks = skipped = dropped = 0

    def flush() -> None:
        nonlocal n, dropped
        if n == 0:
            return
        try:
            out.put_nowait(CanaryBatch(deadlines[:n].copy(), lateness[:n].copy()))
        except queue.Full:
            dropped += 1
        n = 0

    if ready is not None:
        ready.set()
    cpu0 = cpu_clock()
    t0 = clock()
    k = 0
    now = t0
    while not stop_event.is_set() and (max_ticks is None or ticks < max_ticks):
        deadline = t0 + k * period_s
        now = waiter.wait_until(deadline)
        deadlines[n] = deadline
        lateness[n] = now - deadline
        n += 1
        ticks += 1
        if n == batch_ticks:
            flush()
        nxt = k + 1
        if now > deadline + period_s:
            nxt = max(nxt, math.ceil((now - t0) / period_s))
            skipped += nxt - k - 1
        k = nxt
    flush()
    end = CanaryEnd(
        ticks=ticks,
        skipped=skipped,
        dropped_batches=dropped,
        wall_s=now - t0,
        spin_s=waiter.spun_s,
        cpu_s=cpu_clock() - cpu0,
        period_s=period_s,
        spin_margin_s=spin_s,
        scheduling=scheduling,
    )
    # Stopped: now waiting is harmless, and the reader drains while it waits for this.
    for _ in range(100):
        try:
            out.put_nowait(end)
            break
        except queue.Full:
            sleep(0.01)
    return end


# --- judging ------------------------------------------------------------------------
def _lateness_summary(hist: StreamingHistogram) -> dict[str, float | None]:
    s = hist.summary(digits=4)
    return {"p50": s["p50"], "p99": s["p99"], "max": s["max"]}


class CanaryMonitor:
    """The reader's side: lateness percentiles and the host's late ticks, bounded.

    Feed it what the canary sent (:meth:`add`, :meth:`drain`); :meth:`judge` the
    loop's missed deadlines against it. Memory: one histogram, at most
    ``max_late_events`` late ticks and ``max_runs`` stretches of contiguous coverage
    (a new stretch starts only where ticks are missing: a dropped batch, a restart).
    """

    def __init__(
        self,
        late_ms: float = LATE_MS,
        period_s: float = PERIOD_S,
        max_late_events: int = 100_000,
        max_runs: int = 10_000,
    ) -> None:
        if not (math.isfinite(late_ms) and late_ms > 0):
            raise ValueError(f"late_ms must be > 0, got {late_ms!r}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.late_s = late_ms / 1e3
        self.period_s = period_s
        self.lateness_ms = StreamingHistogram()
        self._late: deque[tuple[float, float]] = deque(maxlen=max_late_events)
        self._runs: deque[list[float]] = deque(maxlen=max_runs)
        self.end: CanaryEnd | None = None

    def add(self, item: CanaryBatch | CanaryEnd) -> None:
        if isinstance(item, CanaryEnd):
            self.end = item
            return
        d = np.asarray(item.deadline_s, dtype=np.float64)
        late = np.asarray(item.lateness_s, dtype=np.float64)
        if d.shape != late.shape or d.ndim != 1:
            raise ValueError(f"canary batch: {d.shape} deadlines but {late.shape} lateness")
        if d.size == 0:
            return
        self.lateness_ms.add_many(late * 1e3)
        for i in np.flatnonzero(late > self.late_s):
            self._late.append((float(d[i]), float(late[i])))
        # A tick watched the host from its deadline to its wake-up; consecutive ticks
        # at most two periods apart (one skipped by re-anchoring) form one stretch.
        ends = d + np.maximum(late, 0.0)
        gap = 2.0 * self.period_s
        cuts = [0, *(np.flatnonzero(d[1:] > ends[:-1] + gap) + 1).tolist(), d.size]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            start, stop = float(d[a]), float(ends[a:b].max())
            if self._runs and start <= self._runs[-1][1] + gap:
                self._runs[-1][1] = max(self._runs[-1][1], stop)
            else:
                self._runs.append([start, stop])

    def drain(self, source: Any, max_items: int = 10_000) -> int:
        """Take everything waiting in a queue (``get_nowait``) without blocking."""
        taken = 0
        while taken < max_items:
            try:
                item = source.get_nowait()
            except (queue.Empty, EOFError, OSError):
                break
            self.add(item)
            taken += 1
        return taken

    def _window(self, miss_deadline_s: float, margin_s: float | None) -> tuple[float, float]:
        margin = self.period_s if margin_s is None else margin_s
        return miss_deadline_s - margin, miss_deadline_s + self.period_s + margin

    def covered(self, miss_deadline_s: float, margin_s: float | None = None) -> bool:
        """Whether the canary was watching during that loop tick (give or take a margin)."""
        lo, hi = self._window(miss_deadline_s, margin_s)
        return any(a <= hi and b >= lo for a, b in self._runs)

    def explained(self, miss_deadline_s: float, margin_s: float | None = None) -> bool:
        """Whether the canary was held up by more than ``late_ms`` during that tick."""
        lo, hi = self._window(miss_deadline_s, margin_s)
        return any(d <= hi and d + late >= lo for d, late in self._late)

    def judge(
        self, miss_deadline_s: Iterable[float], margin_s: float | None = None
    ) -> dict[str, Any]:
        """``{canary: {lateness_ms: {p50, p99, max}, ticks, ...}, missed, missed_explained,
        missed_unexplained, missed_unjudged}`` for the loop's missed deadlines."""
        explained = unexplained = unjudged = 0
        misses = [float(t) for t in miss_deadline_s]
        for t in misses:
            if self.explained(t, margin_s):
                explained += 1
            elif not self.covered(t, margin_s):
                unjudged += 1
            else:
                unexplained += 1
        canary: dict[str, Any] = {
            "lateness_ms": _lateness_summary(self.lateness_ms),
            "ticks": self.lateness_ms.count,
            "late_ticks": len(self._late),
            "late_ms_threshold": round(self.late_s * 1e3, 4),
        }
        if self.end is not None:
            canary.update(
                skipped=self.end.skipped,
                dropped_batches=self.end.dropped_batches,
                spin_margin_ms=round(self.end.spin_margin_s * 1e3, 4),
                spin_share=round(self.end.spin_share, 4),
                cpu_share=round(self.end.cpu_share, 4),
                scheduling=self.end.scheduling,
            )
        return {
            "canary": canary,
            "missed": len(misses),
            "missed_explained": explained,
            "missed_unexplained": unexplained,
            "missed_unjudged": unjudged,
        }


def judge_misses(
    canary_deadline_s: Sequence[float] | FloatArray,
    canary_lateness_s: Sequence[float] | FloatArray,
    miss_deadline_s: Iterable[float],
    period_s: float = PERIOD_S,
    late_ms: float = LATE_MS,
    margin_s: float | None = None,
) -> dict[str, Any]:
    """The canary's lateness percentiles and the loop's unexplained misses, from arrays.

    ``canary_deadline_s``/``canary_lateness_s``: every canary tick (monotonic seconds,
    seconds late); ``miss_deadline_s``: the deadline of each tick the loop missed, on
    the same clock. See the module doc for when a miss counts as explained.
    """
    d = np.asarray(canary_deadline_s, dtype=np.float64)
    late = np.asarray(canary_lateness_s, dtype=np.float64)
    if d.shape != late.shape or d.ndim != 1:
        raise ValueError(
            f"canary deadlines and lateness must be 1-d and alike, got {d.shape} and {late.shape}"
        )
    if d.size > 1 and np.any(np.diff(d) <= 0):
        raise ValueError("canary deadlines must increase")
    mon = CanaryMonitor(late_ms=late_ms, period_s=period_s, max_late_events=max(1, d.size))
    mon.add(CanaryBatch(d, late))
    return mon.judge(miss_deadline_s, margin_s)


def _canary_main(
    stop: Any,
    out: Any,
    period_s: float,
    spin_s: float,
    ready: Any,
    parent_pid: int,
    rt: tuple[str, int] | None = None,
) -> None:
    """The canary's process: it ends with its parent, even one that was killed. ``rt``
    (policy, priority): the loop's, so the canary judges the host as the loop sees it
    (not pinned: on the loop's core it would delay the loop and itself by a tick's
    work); its memory is locked like the loop's."""
    scheduling = None
    if rt is not None:
        from controller.runtime.realtime import apply_scheduling

        scheduling = apply_scheduling(rt[0], rt[1], cpu=None).as_dict()

    # Its owner stops it, also when a service manager signals the whole process group.
    ignore_stop_signals()  # the runtime decides when we stop
    watch_parent(parent_pid, stop, 0.2, name="canary-parent")
    run_canary(stop, out, period_s, spin_s, ready=ready, scheduling=scheduling)


class CanaryProcess:
    """The canary in its own OS process (spawned: nothing inherited), with its reader.

    ``start()``; call :meth:`poll` now and then in long runs (the queue is bounded);
    ``stop()`` returns the :class:`CanaryMonitor` with everything the canary sent.
    """

    def __init__(
        self,
        period_s: float = PERIOD_S,
        spin_s: float = 0.0,
        late_ms: float = LATE_MS,
        queue_batches: int = 1200,
        ctx: Any | None = None,
        rt: tuple[str, int] | None = None,
    ) -> None:
        self._ctx = ctx if ctx is not None else multiprocessing.get_context("spawn")
        self.period_s, self.spin_s = period_s, spin_s
        #: (policy, priority) the canary asks for (None: it keeps its parent's).
        self.rt = rt
        self.monitor = CanaryMonitor(late_ms=late_ms, period_s=period_s)
        # Flags that take no lock: a multiprocessing Event's set() waits, without a
        # timeout, for every process sleeping in its wait() to wake - a canary killed
        # there (SIGTERM to the whole process group) hung the server's stop for good.
        self._stop = SharedFlag(self._ctx)
        self._ready = SharedFlag(self._ctx)
        self._queue = self._ctx.Queue(maxsize=queue_batches)
        self._proc: WorkerProcess | None = None

    def start(self, wait_s: float = 60.0) -> CanaryProcess:
        """Start the process and wait (up to ``wait_s``) until it ticks."""
        self._proc = WorkerProcess(
            self._ctx,
            _canary_main,
            (
                self._stop,
                self._queue,
                self.period_s,
                self.spin_s,
                self._ready,
                os.getpid(),
                self.rt,
            ),
            "hipexo-canary",
        ).start()
        if wait_s > 0 and not self._ready.wait(wait_s):
            self.stop(timeout_s=1.0)
            raise RuntimeError(f"the canary process did not start within {wait_s} s")
        return self

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def poll(self) -> int:
        return self.monitor.drain(self._queue)

    def take(self, max_items: int = 10_000) -> list[CanaryBatch | CanaryEnd]:
        """What the canary sent since the last call (for readers with monitors of their
        own, e.g. one per trial); also fed to :attr:`monitor`."""
        items: list[CanaryBatch | CanaryEnd] = []
        for _ in range(max_items):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            except (EOFError, OSError, ValueError):
                break
            self.monitor.add(item)
            items.append(item)
        return items

    def stop(self, timeout_s: float = 5.0) -> CanaryMonitor:
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        while self._proc is not None and self.monitor.end is None:
            if time.monotonic() > deadline:
                break
            try:
                self.monitor.add(self._queue.get(timeout=0.05))
            except queue.Empty:
                if not self._proc.is_alive():
                    self.poll()
                    break
        self.poll()
        if self._proc is not None:
            self._proc.stop(None, max(0.1, deadline - time.monotonic()), grace_s=1.0)
        return self.monitor

    def __enter__(self) -> CanaryProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None and self._proc.is_alive():
            self.stop()
