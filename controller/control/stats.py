"""Fixed-memory statistics for long trials: streaming percentiles and ring buffers.

A 4 h clinic trial is 1.44 M ticks at 100 Hz. Keeping every period, compute time and
error grows the controller by ~8 bytes per value per tick (~35 MB per series over 4 h)
and makes each percentile a sort of everything seen. These structures hold a bounded
amount whatever the trial's length:

- :class:`StreamingHistogram` - counts in logarithmic buckets, the idea of HdrHistogram
  (Tene, "HdrHistogram: a high dynamic range histogram", hdrhistogram.org): every value
  lands in a bucket no wider than ``rel_resolution`` of its value, so any percentile is
  known to that relative resolution from a fixed array of counts, while count, sum, min
  and max are exact. Default layout: 1 µs .. 100 s in milliseconds at 1 %, 1 853
  buckets, 15 kB.
- :class:`RingBuffer` - the last N rows of a float series (the loop's "last second"
  figures, the dashboard's recent window).
- :class:`BoundedLog` - the first and the last messages of a trial, and how many were
  left out between them.
- :class:`PhaseErrorWindows` - the loop's early/late phase RMSE against the simulator's
  truth, exact, from the first and last ``window_s`` seconds only.

Percentile convention: nearest rank (numpy ``method="inverted_cdf"``): the reported
p-th percentile is the bucket of the smallest value with at least p % of the values at
or below it; the bucket is reported by its geometric centre, clipped to [min, max].
Hence for a true percentile v >= ``lowest``: |reported - v| <= v * (sqrt(1 + r) - 1)
(0.5 % at r = 1 %); for v < ``lowest`` (including negative values): the reported value
lies in [min, lowest]; for v >= ``highest``, the reported value is ``max``. ``max``,
``min``, ``count`` and ``mean`` are exact.
"""

from __future__ import annotations

import math
from array import array
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class StreamingHistogram:
    """Percentiles of a stream of positive values in fixed memory (see module doc)."""

    def __init__(
        self, lowest: float = 1e-3, highest: float = 1e5, rel_resolution: float = 0.01
    ) -> None:
        if not (math.isfinite(lowest) and lowest > 0):
            raise ValueError(f"lowest must be a finite value > 0, got {lowest!r}")
        if not (math.isfinite(highest) and highest > lowest):
            raise ValueError(f"highest must be finite and > lowest ({lowest}), got {highest!r}")
        if not (0 < rel_resolution < 1):
            raise ValueError(f"rel_resolution must be in (0, 1), got {rel_resolution!r}")
        self.lowest, self.highest, self.rel_resolution = lowest, highest, rel_resolution
        self._log_base = math.log1p(rel_resolution)
        self._log_lowest = math.log(lowest)
        # Bucket 0: below ``lowest``; 1..n: [lowest (1+r)^(i-1), lowest (1+r)^i); last: above.
        self._n_log = math.ceil(math.log(highest / lowest) / self._log_base)
        self._counts = array("q", bytes(8 * (self._n_log + 2)))
        self.count = 0
        self.nonfinite = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    # --- writing ------------------------------------------------------------------------
    def _index(self, value: float) -> int:
        if value < self.lowest:
            return 0
        if value >= self.highest:
            return self._n_log + 1
        i = int((math.log(value) - self._log_lowest) / self._log_base) + 1
        return min(i, self._n_log)

    def add(self, value: float) -> None:
        """Count one value; NaN and infinities are counted apart (``nonfinite``), never raise."""
        if not math.isfinite(value):
            self.nonfinite += 1
            return
        self._counts[self._index(value)] += 1
        self.count += 1
        self.total += value
        if value < self.min:
            self.min = value
        if value > self.max:
            self.max = value

    def add_many(self, values: Iterable[float] | FloatArray) -> None:
        a = np.asarray(values, dtype=np.float64).ravel()
        ok = np.isfinite(a)
        self.nonfinite += int(a.size - np.count_nonzero(ok))
        a = a[ok]
        if not a.size:
            return
        idx = np.zeros(a.size, dtype=np.int64)
        mid = (a >= self.lowest) & (a < self.highest)
        idx[mid] = np.minimum(
            ((np.log(a[mid]) - self._log_lowest) / self._log_base).astype(np.int64) + 1,
            self._n_log,
        )
        idx[a >= self.highest] = self._n_log + 1
        counts = self.counts
        counts += np.bincount(idx, minlength=counts.size)
        self.count += int(a.size)
        self.total += float(a.sum())
        self.min = min(self.min, float(a.min()))
        self.max = max(self.max, float(a.max()))

    def merge(self, other: StreamingHistogram) -> None:
        """Add another histogram of the same layout (e.g. from another process)."""
        if other.layout != self.layout:
            raise ValueError(f"cannot merge layout {other.layout} into {self.layout}")
        counts = self.counts
        counts += other.counts
        self.count += other.count
        self.nonfinite += other.nonfinite
        self.total += other.total
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def reset(self) -> None:
        self.counts[:] = 0
        self.count = self.nonfinite = 0
        self.total = 0.0
        self.min, self.max = math.inf, -math.inf

    # --- reading ------------------------------------------------------------------------
    @property
    def counts(self) -> NDArray[np.int64]:
        """The bucket counts, a view (writes go into the histogram)."""
        return np.frombuffer(self._counts, dtype=np.int64)

    @property
    def layout(self) -> tuple[float, float, float]:
        return (self.lowest, self.highest, self.rel_resolution)

    @property
    def nbytes(self) -> int:
        return len(self._counts) * self._counts.itemsize

    def bucket_edges(self) -> FloatArray:
        """Edges of buckets 1..n (n + 1 values); bucket 0 is below, n + 1 above them."""
        return np.asarray(
            self.lowest * np.exp(self._log_base * np.arange(self._n_log + 1)), dtype=np.float64
        )

    def _representative(self, i: int) -> float:
        if i == 0:
            v = self.lowest
        elif i > self._n_log:
            v = self.max
        else:
            v = self.lowest * math.exp(self._log_base * (i - 0.5))
        return min(max(v, self.min), self.max)

    def percentile(self, q: float) -> float | None:
        """Nearest-rank ``q``-th percentile (0..100); None when empty."""
        if not 0 <= q <= 100:
            raise ValueError(f"percentile must be within [0, 100], got {q!r}")
        if self.count == 0:
            return None
        if q == 0:
            return self.min
        if q == 100:
            return self.max
        rank = max(1, math.ceil(q / 100.0 * self.count))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        return self._representative(i)

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def summary(self, digits: int = 4) -> dict[str, Any]:
        """``{n, p50, p99, max, mean}``, rounded; None values when empty."""

        def r(v: float | None) -> float | None:
            return None if v is None else round(v, digits)

        return {
            "n": self.count,
            "p50": r(self.percentile(50)),
            "p99": r(self.percentile(99)),
            "max": r(self.max if self.count else None),
            "mean": r(self.mean),
        }

    def histogram(self) -> tuple[FloatArray, NDArray[np.int64]]:
        """(left edges, counts) of the non-empty buckets, for plots."""
        counts = self.counts
        nz = np.flatnonzero(counts)
        edges = np.concatenate([[min(self.min, self.lowest)], self.bucket_edges()])
        return np.asarray(edges[np.minimum(nz, edges.size - 1)]), counts[nz].copy()

    # --- transport ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able, only the non-empty buckets: to ship between processes or to a file."""
        counts = self.counts
        nz = np.flatnonzero(counts)
        return {
            "layout": list(self.layout),
            "buckets": {str(int(i)): int(counts[i]) for i in nz},
            "count": self.count,
            "nonfinite": self.nonfinite,
            "total": self.total,
            "min": self.min if self.count else None,
            "max": self.max if self.count else None,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StreamingHistogram:
        try:
            h = cls(*(float(v) for v in d["layout"]))
            counts = h.counts
            for i, c in d["buckets"].items():
                counts[int(i)] = int(c)
            h.count, h.nonfinite, h.total = int(d["count"]), int(d["nonfinite"]), float(d["total"])
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"not a StreamingHistogram dict ({exc!r})") from exc
        if int(counts.sum()) != h.count:
            raise ValueError("StreamingHistogram dict: bucket counts do not add up to count")
        if h.count:
            h.min, h.max = float(d["min"]), float(d["max"])
        return h


class RingBuffer:
    """The last ``capacity`` rows of ``width`` floats, preallocated."""

    def __init__(self, capacity: int, width: int = 1) -> None:
        if capacity < 1 or width < 1:
            raise ValueError(f"capacity and width must be >= 1, got {capacity}, {width}")
        self.capacity, self.width = capacity, width
        self._buf = np.full((capacity, width), np.nan)
        self.total = 0  # rows ever appended

    def append(self, *row: float) -> None:
        if len(row) != self.width:
            raise ValueError(f"a row has {self.width} values, got {len(row)}")
        self._buf[self.total % self.capacity] = row
        self.total += 1

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def last(self, n: int | None = None) -> FloatArray:
        """The newest ``n`` rows (all held when None), oldest first; (n,) when width 1."""
        held = len(self)
        n = held if n is None else max(0, min(n, held))
        idx = np.arange(self.total - n, self.total) % self.capacity
        rows = self._buf[idx]
        return rows[:, 0] if self.width == 1 else rows

    @property
    def nbytes(self) -> int:
        return int(self._buf.nbytes)


class BoundedLog:
    """The first ``head`` and last ``tail`` messages, and the count of those between."""

    def __init__(self, head: int = 50, tail: int = 200) -> None:
        if head < 0 or tail < 1:
            raise ValueError(f"head must be >= 0 and tail >= 1, got {head}, {tail}")
        self._head_cap = head
        self.head: list[str] = []
        self.tail: deque[str] = deque(maxlen=tail)
        self.total = 0

    def append(self, message: str) -> None:
        self.total += 1
        if len(self.head) < self._head_cap:
            self.head.append(message)
        else:
            self.tail.append(message)

    @property
    def dropped(self) -> int:
        return self.total - len(self.head) - len(self.tail)

    def last(self, n: int) -> list[str]:
        """The newest ``n`` messages held, oldest first."""
        held = self.head + list(self.tail)
        return held[-n:] if n > 0 else []

    def __len__(self) -> int:
        return len(self.head) + len(self.tail)


class PhaseErrorWindows:
    """Early and late phase RMSE vs truth over a trial, exact, in bounded memory.

    The loop reports the RMSE of |error| over the first and the last ``span`` seconds,
    ``span = min(window_s, duration / 3)``. Only rows within ``window_s`` of the start
    or of the newest row can fall in those windows, so two fixed buffers of
    ``window_s * rate_hz + 1`` rows (time, left, right) hold all that is ever needed.
    Times must increase by at least one tick between rows.
    """

    def __init__(self, rate_hz: float, window_s: float = 20.0) -> None:
        if rate_hz <= 0 or window_s <= 0:
            raise ValueError(f"rate_hz and window_s must be > 0, got {rate_hz}, {window_s}")
        self.window_s = window_s
        rows = math.ceil(window_s * rate_hz) + 1
        self._early = np.full((rows, 3), np.nan)
        self._n_early = 0
        self._late = RingBuffer(rows, 3)

    def add(self, t_s: float, left_abs_err: float, right_abs_err: float) -> None:
        if self._n_early < len(self._early):
            self._early[self._n_early] = (t_s, left_abs_err, right_abs_err)
            self._n_early += 1
        self._late.append(t_s, left_abs_err, right_abs_err)

    def __len__(self) -> int:
        return self._late.total

    def summary(self) -> dict[str, Any]:
        if not self._late.total:
            return {}
        early, late = self._early[: self._n_early], self._late.last()
        t0, t1 = float(early[0, 0]), float(late[-1, 0])
        span = min(self.window_s, (t1 - t0) / 3)
        e = early[early[:, 0] <= t0 + span, 1:]
        lt = late[late[:, 0] >= t1 - span, 1:]
        with np.errstate(all="ignore"):
            return {
                "early_rmse_pct": round(float(np.sqrt(np.nanmean(e**2))), 3),
                "late_rmse_pct": round(float(np.sqrt(np.nanmean(lt**2))), 3),
                "window_s": round(float(span), 1),
            }

    @property
    def nbytes(self) -> int:
        return int(self._early.nbytes) + self._late.nbytes


#: An update's stages in order (:meth:`LoopStats.update_stages`): the loop building the
#: job, the job to the controller's link thread and on to the adaptation process
#: (controller.runtime.adaptation_link), the features, the ranking and the solve (or
#: Adam) there, packing the result, the result back to the controller's link, and
#: waiting for (and reaching) the tick that applies it.
UPDATE_STAGES = (
    "trigger",
    "to_link",
    "to_adaptation",
    "features",
    "ranking",
    "solve",
    "pack",
    "hand_back",
    "apply",
)


class LoopStats:
    """Everything the 100 Hz loop measures about itself, in fixed memory.

    A drop-in for loop.py's growing ``periods_ms``, ``compute_ms``, ``latency_ms``,
    ``errors`` and ``log``: the loop calls :meth:`tick` once per tick with its start,
    end and deadline (monotonic seconds), and keeps re-anchoring itself. :meth:`recent`
    gives the once-a-second figures, :meth:`summary` the trial's, in the keys loop.py's
    summary uses, plus ``period_hist`` and ``jitter_hist`` (:class:`StreamingHistogram`
    dicts of the period and of |period - nominal|, for bench's picture) and
    ``missed_deadline_s`` (the deadline of each miss, newest ``max_misses``, for
    :mod:`controller.runtime.canary` to judge).
    """

    def __init__(
        self,
        rate_hz: float,
        recent_ticks: int = 100,
        max_misses: int = 10_000,
        log_head: int = 50,
        log_tail: int = 200,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.period_ms = 1e3 / rate_hz
        self.periods = StreamingHistogram()
        self.jitter = StreamingHistogram()
        self.compute = StreamingHistogram()
        self.latency = StreamingHistogram()
        # Stages from 10 µs at 10 % (percentiles within 5 %): 1.4 kB each.
        self.stages = {name: StreamingHistogram(1e-2, 1e5, 0.1) for name in UPDATE_STAGES}
        self.recent_periods = RingBuffer(recent_ticks)
        self.recent_compute = RingBuffer(recent_ticks)
        self.errors = PhaseErrorWindows(rate_hz)
        self.log = BoundedLog(log_head, log_tail)
        self.missed = 0
        self.missed_deadline_s: deque[float] = deque(maxlen=max_misses)
        #: Each miss's cause (:meth:`explain_miss`), beside ``missed_deadline_s``; the
        #: count of every cause; the newest misses' parts (ms) for a reader.
        self.missed_cause: deque[str] = deque(maxlen=max_misses)
        self.miss_causes: dict[str, int] = {}
        self.miss_detail: deque[dict[str, Any]] = deque(maxlen=50)
        self._prev_start = math.nan

    def tick(self, start_s: float, end_s: float, deadline_s: float) -> bool:
        """Record one tick; True when it missed (ended after deadline + period)."""
        if math.isfinite(self._prev_start):
            p = (start_s - self._prev_start) * 1e3
            self.periods.add(p)
            self.jitter.add(abs(p - self.period_ms))
            self.recent_periods.append(p)
        self._prev_start = start_s
        c = (end_s - start_s) * 1e3
        self.compute.add(c)
        self.recent_compute.append(c)
        missed = end_s > deadline_s + self.period_ms / 1e3
        if missed:
            self.missed += 1
            self.missed_deadline_s.append(deadline_s)
        return missed

    def explain_miss(self, cause: str, parts_ms: Mapping[str, float]) -> None:
        """The cause of the miss :meth:`tick` just counted, and its parts (ms)."""
        self.missed_cause.append(cause)
        self.miss_causes[cause] = self.miss_causes.get(cause, 0) + 1
        deadline = self.missed_deadline_s[-1] if self.missed_deadline_s else math.nan
        self.miss_detail.append({"deadline_s": deadline, "cause": cause, **parts_ms})

    def update_stages(self, ms: Mapping[str, float]) -> None:
        """One update's stages (ms, :data:`UPDATE_STAGES`; NaN: not measured there)."""
        for name, value in ms.items():
            self.stages[name].add(value)

    def stages_summary(self) -> dict[str, dict[str, float | None]]:
        """Each stage's p50 / p99 / max (ms) over the trial's updates."""
        out = {}
        for name, h in self.stages.items():
            s = h.summary(3)
            out[name] = {"n": s["n"], "p50": s["p50"], "p99": s["p99"], "max": s["max"]}
        return out

    def recent(self) -> dict[str, float | None]:
        """Mean period and compute, and the jitter p99, over the last ``recent_ticks``."""
        p, c = self.recent_periods.last(), self.recent_compute.last()
        return {
            "period_ms": float(p.mean()) if p.size else None,
            "compute_ms": float(c.mean()) if c.size else None,
            "jitter_p99_ms": (
                round(float(np.percentile(np.abs(p - self.period_ms), 99)), 4) if p.size else None
            ),
        }

    def summary(self) -> dict[str, Any]:
        def pmax(h: StreamingHistogram, digits: int = 4) -> dict[str, float | None]:
            s = h.summary(digits)
            return {"p50": s["p50"], "p99": s["p99"], "max": s["max"]}

        jitter = pmax(self.jitter)
        return {
            "missed_deadlines": self.missed,
            "missed_deadline_s": list(self.missed_deadline_s),
            "missed_cause": list(self.missed_cause),
            "miss_causes": dict(self.miss_causes),
            "miss_detail": list(self.miss_detail),
            "period_jitter_p99_ms": jitter["p99"],
            "period_jitter_max_ms": jitter["max"],
            "compute_ms": pmax(self.compute),
            "latency_ms": pmax(self.latency, 3),
            "phase_vs_truth": self.errors.summary(),
            "period_hist": self.periods.to_dict(),
            "jitter_hist": self.jitter.to_dict(),
            "log": self.log.last(20),
            "log_dropped": self.log.dropped,
        }


class LabelPhaseError:
    """Phase error of the estimate against the retrospective heel-strike labels.

    The labels are the ones the adaptation itself trains on (linear 0 -> 100 % between two
    heel strikes, :func:`controller.adaptation.adapter.backward_labels`), so this figure exists on a
    real device, where no true phase does. The loop writes each tick's estimate with
    :meth:`push`; once a cycle's closing heel strike is known, :meth:`cycle` scores it.
    Memory is fixed: a ring of ``capacity`` ticks of estimates (longer than any cycle) and
    per-cycle sums of the last ``window_s`` seconds.

    ``summary()`` gives ``rmse_pct`` (every labelled cycle of the trial, both legs) and
    ``late_rmse_pct`` (the cycles ending in the last ``window_s`` seconds, as the truth
    figure's late window), ``cycles`` per leg.
    """

    def __init__(self, rate_hz: float, capacity: int, window_s: float = 20.0) -> None:
        self.rate_hz, self.capacity, self.window_s = rate_hz, capacity, window_s
        self._est = np.full((2, capacity), np.nan)
        self._sse = [0.0, 0.0]
        self._n = [0, 0]
        self._cycles = [0, 0]
        self._last_end = [-1, -1]
        self._recent: deque[tuple[float, float, int]] = deque()

    def push(self, tick: int, left_pct: float, right_pct: float) -> None:
        self._est[0, tick % self.capacity] = left_pct
        self._est[1, tick % self.capacity] = right_pct

    def cycle(self, side: int, start_tick: int, end_tick: int, now_tick: int) -> None:
        """Score the cycle [start, end) of ``side``; a cycle already scored is skipped."""
        if start_tick < self._last_end[side] or not 0 < end_tick - start_tick < self.capacity:
            return
        if now_tick - start_tick >= self.capacity or end_tick > now_tick + 1:
            return
        ticks = np.arange(start_tick, end_tick)
        est = self._est[side, ticks % self.capacity]
        label = (ticks - start_tick) / (end_tick - start_tick) * 100.0
        err = np.mod(est - label + 50.0, 100.0) - 50.0
        err = err[np.isfinite(err)]
        self._last_end[side] = end_tick
        if not err.size:
            return
        sse = float(np.sum(err * err))
        self._sse[side] += sse
        self._n[side] += int(err.size)
        self._cycles[side] += 1
        t = end_tick / self.rate_hz
        self._recent.append((t, sse, int(err.size)))
        while self._recent and self._recent[0][0] < t - self.window_s:
            self._recent.popleft()

    def summary(self) -> dict[str, Any]:
        n = sum(self._n)
        if not n:
            return {"rmse_pct": None, "late_rmse_pct": None, "cycles": self._cycles_dict()}
        late_n = sum(r[2] for r in self._recent)
        late = math.sqrt(sum(r[1] for r in self._recent) / late_n) if late_n else None
        return {
            "rmse_pct": round(math.sqrt(sum(self._sse) / n), 3),
            "late_rmse_pct": round(late, 3) if late is not None else None,
            "window_s": self.window_s,
            "cycles": self._cycles_dict(),
        }

    def _cycles_dict(self) -> dict[str, int]:
        return {"left": self._cycles[0], "right": self._cycles[1]}
