"""Bounded statistics: percentiles within the stated resolution, memory flat over 4 h."""

from __future__ import annotations

import json
import math
import sys
import tracemalloc
from collections import deque

import numpy as np
import pytest

from controller.control.stats import (
    BoundedLog,
    LoopStats,
    PhaseErrorWindows,
    RingBuffer,
    StreamingHistogram,
)

R = 0.01
TOL = math.sqrt(1 + R) - 1  # relative resolution of any percentile (module doc)


def exact(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q, method="inverted_cdf"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_are_within_the_stated_resolution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Loop-like: periods near 10 ms, a heavy tail of host stalls, compute in µs.
    values = np.concatenate(
        [
            rng.normal(10.0, 0.05, 20_000),
            rng.lognormal(np.log(0.03), 1.0, 20_000),
            rng.exponential(15.0, 200),
        ]
    )
    h = StreamingHistogram(rel_resolution=R)
    for v in values[:5000]:
        h.add(float(v))  # the per-tick path
    h.add_many(values[5000:])  # the batch path lands in the same buckets
    assert h.count == values.size
    for q in (1, 25, 50, 90, 99, 99.9):
        got, want = h.percentile(q), exact(values, q)
        assert got is not None
        assert abs(got - want) <= TOL * want + 1e-12, (q, got, want)
    assert h.max == values.max() and h.min == values.min()
    assert h.mean == pytest.approx(values.mean(), rel=1e-12)
    s = h.summary()
    assert s["n"] == values.size and s["max"] == round(values.max(), 4)


def test_values_outside_the_range_and_non_finite_ones() -> None:
    h = StreamingHistogram(lowest=1e-3, highest=100.0)
    h.add_many([-0.5, 0.0, 0.0004, 250.0])
    h.add(math.nan)
    h.add(math.inf)
    assert h.count == 4 and h.nonfinite == 2
    # Below ``lowest``: reported within [min, lowest]; above ``highest``: the max.
    p25 = h.percentile(25)
    assert p25 is not None and -0.5 <= p25 <= 1e-3
    assert h.percentile(100) == 250.0 and h.percentile(99) == 250.0
    assert h.percentile(0) == -0.5
    assert StreamingHistogram().percentile(50) is None
    assert StreamingHistogram().summary()["p99"] is None


def test_merge_and_round_trip_equal_one_histogram_of_everything() -> None:
    rng = np.random.default_rng(4)
    a_vals, b_vals = rng.lognormal(0, 1, 3000), rng.lognormal(1, 0.5, 2000)
    a, b, both = StreamingHistogram(), StreamingHistogram(), StreamingHistogram()
    a.add_many(a_vals)
    b.add_many(b_vals)
    both.add_many(np.concatenate([a_vals, b_vals]))
    back = StreamingHistogram.from_dict(json.loads(json.dumps(b.to_dict())))
    a.merge(back)
    np.testing.assert_array_equal(a.counts, both.counts)
    assert a.summary() == both.summary()
    with pytest.raises(ValueError, match="cannot merge layout"):
        a.merge(StreamingHistogram(rel_resolution=0.02))
    broken = b.to_dict()
    broken["count"] += 1
    with pytest.raises(ValueError, match="do not add up"):
        StreamingHistogram.from_dict(broken)
    with pytest.raises(ValueError, match="not a StreamingHistogram"):
        StreamingHistogram.from_dict({"layout": [1e-3, 1e5, 0.01]})


def test_bad_layouts_and_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="lowest must be"):
        StreamingHistogram(lowest=0.0)
    with pytest.raises(ValueError, match="highest must be"):
        StreamingHistogram(lowest=1.0, highest=1.0)
    with pytest.raises(ValueError, match=r"rel_resolution must be in \(0, 1\)"):
        StreamingHistogram(rel_resolution=1.5)
    with pytest.raises(ValueError, match=r"within \[0, 100\]"):
        StreamingHistogram().percentile(101)
    with pytest.raises(ValueError, match="a row has 3 values"):
        RingBuffer(4, 3).append(1.0)
    with pytest.raises(ValueError, match="capacity and width"):
        RingBuffer(0)


def test_ring_buffer_keeps_the_newest_rows_in_order() -> None:
    r = RingBuffer(5)
    assert len(r) == 0 and r.last().size == 0
    for i in range(12):
        r.append(float(i))
    assert r.total == 12 and len(r) == 5
    np.testing.assert_array_equal(r.last(), [7, 8, 9, 10, 11])
    np.testing.assert_array_equal(r.last(2), [10, 11])
    np.testing.assert_array_equal(r.last(99), [7, 8, 9, 10, 11])
    wide = RingBuffer(3, 2)
    for i in range(4):
        wide.append(float(i), float(-i))
    np.testing.assert_array_equal(wide.last(), [[1, -1], [2, -2], [3, -3]])


def test_bounded_log_keeps_first_and_last_messages() -> None:
    log = BoundedLog(head=2, tail=3)
    for i in range(10):
        log.append(f"m{i}")
    assert log.head == ["m0", "m1"] and list(log.tail) == ["m7", "m8", "m9"]
    assert log.dropped == 5 and log.total == 10 and len(log) == 5
    assert log.last(4) == ["m1", "m7", "m8", "m9"]


def _reference_phase_summary(rows: np.ndarray) -> dict[str, float]:
    """What controller/control/loop.py computes from every row it ever kept."""
    t, e = rows[:, 0], rows[:, 1:]
    span = min(20.0, (t[-1] - t[0]) / 3)
    early, late = t <= t[0] + span, t >= t[-1] - span
    return {
        "early_rmse_pct": round(float(np.sqrt(np.nanmean(e[early] ** 2))), 3),
        "late_rmse_pct": round(float(np.sqrt(np.nanmean(e[late] ** 2))), 3),
        "window_s": round(float(span), 1),
    }


@pytest.mark.parametrize("duration_s", [3.0, 45.0, 61.0, 300.0])
def test_phase_windows_equal_keeping_everything(duration_s: float) -> None:
    rng = np.random.default_rng(int(duration_s))
    ticks = np.arange(int(duration_s * 100))
    ticks = ticks[rng.random(ticks.size) > 0.1]  # rows are missing at some ticks
    rows = np.column_stack([ticks / 100.0, rng.gamma(2.0, 3.0, (ticks.size, 2))])
    rows[rng.random(ticks.size) < 0.01, 1] = np.nan
    w = PhaseErrorWindows(100.0)
    for r in rows:
        w.add(*r)
    assert w.summary() == _reference_phase_summary(rows)
    assert PhaseErrorWindows(100.0).summary() == {}


def footprint(obj: object, seen: set[int] | None = None) -> int:
    """Bytes an object holds: arrays by their buffers, containers and attributes deeply."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    size = sys.getsizeof(obj)
    if isinstance(obj, dict):
        size += sum(footprint(k, seen) + footprint(v, seen) for k, v in obj.items())
    elif isinstance(obj, (list, tuple, set, deque)):
        size += sum(footprint(v, seen) for v in obj)
    elif hasattr(obj, "__dict__"):
        size += footprint(vars(obj), seen)
    return size


def test_memory_is_constant_over_a_four_hour_trial() -> None:
    """1.44 M ticks of a simulated 100 Hz clock (not wall time) through the per-tick
    paths the loop uses. The structures' footprint after 1 h equals that after 4 h,
    and nothing allocated during the last 20 000 ticks survives them (traced)."""
    rate, ticks, traced_ticks = 100.0, 4 * 3600 * 100, 20_000
    stats = LoopStats(rate)
    rng = np.random.default_rng(0)
    chunk = 20_000
    sizes: dict[int, int] = {}
    traced = 0
    for start in range(0, ticks, chunk):
        jitter = rng.normal(0.0, 1e-5, chunk).tolist()  # the fake clock's wake-up spread
        work = rng.gamma(2.0, 1e-4, chunk).tolist()
        err = rng.gamma(2.0, 2.0, chunk).tolist()
        if start == ticks - traced_ticks:
            tracemalloc.start()
            before = tracemalloc.get_traced_memory()[0]
        for j in range(chunk):
            k = start + j
            deadline = k / rate
            now = deadline + abs(jitter[j])
            stats.tick(now, now + work[j], deadline)
            stats.errors.add(deadline, err[j], err[j])
            if k % 300 == 0:
                stats.latency.add(err[j])
                stats.log.append(f"info: update {k:08d}")
        if start == ticks - traced_ticks:
            traced = tracemalloc.get_traced_memory()[0] - before
            tracemalloc.stop()
        if start + chunk in (360_000, ticks):
            sizes[start + chunk] = footprint(stats)
    periods, log = stats.periods, stats.log
    assert periods.count == ticks - 1 and len(stats.errors) == ticks and log.dropped > 0
    # A growing list would have added ~8 B per value per tick: 11.5 MB per series.
    assert sizes[ticks] == sizes[360_000], sizes
    # ~195 kB of histograms and buffers, and 12 kB of an update's stage histograms.
    assert sizes[ticks] < 215_000
    # What the window allocated and kept: the log messages that replaced older ones.
    new_messages = sum(sys.getsizeof(m) for m in list(log.tail)[-(traced_ticks // 300) :])
    assert traced - new_messages < 2048, (traced, new_messages)  # < 0.1 B per tick
    p50 = periods.percentile(50)
    assert p50 is not None and abs(p50 - 10.0) <= 10.0 * TOL


def test_loop_stats_report_what_keeping_every_tick_would() -> None:
    """Against loop.py's arithmetic on full lists, on a fake clock with two stalls."""
    rng = np.random.default_rng(7)
    stats = LoopStats(100.0)
    starts, ends, deadlines = [], [], []
    t0 = 500.0
    for k in range(6000):
        deadline = t0 + k * 0.01
        start = deadline + abs(rng.normal(0, 1e-4)) + (0.012 if k in (1000, 4000) else 0.0)
        end = start + rng.gamma(2.0, 5e-4)
        starts.append(start)
        ends.append(end)
        deadlines.append(deadline)
        stats.tick(start, end, deadline)
        if k % 300 == 0:
            stats.latency.add(float(rng.gamma(3.0, 1.0)))
    periods = np.diff(starts) * 1e3
    jitter = np.abs(periods - 10.0)
    compute = (np.array(ends) - np.array(starts)) * 1e3
    s = stats.summary()
    missed = [d for d, e in zip(deadlines, ends, strict=True) if e > d + 0.01]
    assert s["missed_deadlines"] == len(missed) == 2 and s["missed_deadline_s"] == missed
    assert s["period_jitter_max_ms"] == round(jitter.max(), 4)
    assert s["period_jitter_p99_ms"] == pytest.approx(exact(jitter, 99), rel=TOL, abs=1e-4)
    assert s["compute_ms"]["p50"] == pytest.approx(exact(compute, 50), rel=TOL, abs=1e-4)
    assert s["compute_ms"]["max"] == round(compute.max(), 4)
    assert StreamingHistogram.from_dict(s["period_hist"]).count == periods.size
    recent = stats.recent()
    assert recent["period_ms"] == pytest.approx(periods[-100:].mean())
    assert recent["jitter_p99_ms"] == round(float(np.percentile(jitter[-100:], 99)), 4)
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        LoopStats(0.0)
