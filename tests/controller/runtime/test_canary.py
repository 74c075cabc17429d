"""The canary and the sleep-then-spin waiter, on a fake clock; the judge of misses."""

from __future__ import annotations

import os
import queue
import signal
import threading

import numpy as np
import pytest

from controller.runtime.canary import (
    CanaryBatch,
    CanaryEnd,
    CanaryMonitor,
    CanaryProcess,
    DeadlineWaiter,
    judge_misses,
    run_canary,
)

PERIOD = 0.01


class FakeClock:
    """Monotonic time that moves only when read (``read_s``) or slept on.

    ``sleep`` oversleeps by ``oversleep_s`` like ``time.sleep`` on a real host, and a
    stall scheduled at time T holds the sleeper up by its length once T has passed.
    """

    def __init__(self, read_s: float = 1e-6, oversleep_s: float = 2e-4) -> None:
        self.t = 100.0
        self.read_s, self.oversleep_s = read_s, oversleep_s
        self.stalls: list[tuple[float, float]] = []
        self.reads = 0
        self.slept = 0.0

    def __call__(self) -> float:
        self.t += self.read_s
        self.reads += 1
        return self.t

    def sleep(self, d: float) -> None:
        assert d >= 0
        self.slept += d
        self.t += d + self.oversleep_s
        for at, length in list(self.stalls):
            if self.t >= at:
                self.t += length
                self.stalls.remove((at, length))


class Stop:
    def __init__(self) -> None:
        self.flag = False

    def is_set(self) -> bool:
        return self.flag


def canary_run(clock: FakeClock, ticks: int, spin_s: float = 0.0, **kw: object) -> list[object]:
    out: queue.Queue[object] = queue.Queue()
    run_canary(
        Stop(),
        out,
        PERIOD,
        spin_s,
        max_ticks=ticks,
        clock=clock,
        sleep=clock.sleep,
        cpu_clock=clock,
        **kw,  # type: ignore[arg-type]
    )
    return [out.get_nowait() for _ in range(out.qsize())]


def test_plain_sleep_wakes_late_by_the_oversleep() -> None:
    clock = FakeClock(oversleep_s=2e-4)
    w = DeadlineWaiter(spin_s=0.0, clock=clock, sleep=clock.sleep)
    late = [w.wait_until(100.0 + k * PERIOD) - (100.0 + k * PERIOD) for k in range(1, 50)]
    assert np.allclose(late, 2e-4 + 1e-6, atol=1e-9)
    assert w.spun_s == 0.0


def test_sleep_then_spin_wakes_on_time_and_measures_its_cost() -> None:
    clock = FakeClock(read_s=1e-6, oversleep_s=2e-4)
    w = DeadlineWaiter(spin_s=5e-4, clock=clock, sleep=clock.sleep)
    start = clock.t
    late = []
    for k in range(1, 101):
        deadline = start + k * PERIOD
        late.append(w.wait_until(deadline) - deadline)
    # Never early, and no later than one clock read.
    assert min(late) >= 0 and max(late) <= 1e-6 + 1e-12
    # Each wait spins what the sleep left: 0.5 ms margin - 0.2 ms oversleep = 0.3 ms of 10 ms.
    assert w.spin_share(clock.t - start) == pytest.approx(0.03, rel=0.01)
    # A deadline already past returns at once, neither sleeping nor spinning.
    spun, slept = w.spun_s, clock.slept
    assert w.wait_until(clock.t - 1.0) > clock.t - 1.0
    assert (w.spun_s, clock.slept) == (spun, slept)


def test_canary_reports_every_tick_in_batches_and_a_stall() -> None:
    clock = FakeClock()
    clock.stalls.append((clock.t + 0.5, 0.035))  # a 35 ms host stall half a second in
    items = canary_run(clock, ticks=250, batch_ticks=100)
    batches = [i for i in items if isinstance(i, CanaryBatch)]
    end = items[-1]
    assert isinstance(end, CanaryEnd)
    assert [b.deadline_s.size for b in batches] == [100, 100, 50]
    d = np.concatenate([b.deadline_s for b in batches])
    late = np.concatenate([b.lateness_s for b in batches])
    assert end.ticks == 250 and end.dropped_batches == 0
    # Absolute deadlines on the period grid; the stall re-anchors, skipping 3 of them.
    steps = np.round(np.diff(d) / PERIOD).astype(int)
    assert set(steps.tolist()) == {1, 4}
    assert end.skipped == 3
    big = np.flatnonzero(late > 0.01)
    assert big.size == 1 and 0.03 < late[big[0]] < 0.045
    assert np.median(late) == pytest.approx(2e-4 + 1e-6, abs=1e-9)


def test_a_full_queue_drops_batches_but_never_blocks_the_canary() -> None:
    clock = FakeClock()
    out: queue.Queue[object] = queue.Queue(maxsize=2)
    end = run_canary(
        Stop(),
        out,
        PERIOD,
        0.0,
        batch_ticks=10,
        max_ticks=100,
        clock=clock,
        sleep=clock.sleep,
        cpu_clock=clock,
    )
    assert end.ticks == 100 and end.dropped_batches == 8
    assert out.qsize() == 2


def test_stop_event_ends_the_canary_and_bad_settings_are_refused() -> None:
    clock = FakeClock()
    stop = Stop()
    calls = {"n": 0}

    def sleep(d: float) -> None:
        calls["n"] += 1
        stop.flag = calls["n"] >= 30
        clock.sleep(d)

    out: queue.Queue[object] = queue.Queue()
    end = run_canary(stop, out, PERIOD, clock=clock, sleep=sleep, cpu_clock=clock)
    assert end.ticks == 31  # the first deadline is the start: no sleep before it
    with pytest.raises(ValueError, match="period_s must be > 0"):
        run_canary(stop, out, 0.0)
    with pytest.raises(ValueError, match="batch_ticks must be >= 1"):
        run_canary(stop, out, batch_ticks=0)
    with pytest.raises(ValueError, match=r"spin_s must be within \[0, 1\)"):
        DeadlineWaiter(spin_s=-1e-3)


def _canary_timeline(n: int, stalls: dict[int, float]) -> tuple[np.ndarray, np.ndarray]:
    d = 50.0 + PERIOD * np.arange(n)
    late = np.full(n, 2e-4)
    for i, s in stalls.items():
        late[i] = s
    return d, late


def test_judge_tells_host_stalls_from_the_loops_own_misses() -> None:
    # 60 s of canary; the host stalled the canary 30 ms at tick 1000 and 4 ms at 3000.
    d, late = _canary_timeline(6000, {1000: 0.030, 3000: 0.004})
    loop_phase = 0.0037  # the loop's deadlines are not the canary's
    misses = [
        50.0 + 1000 * PERIOD + 0.012 + loop_phase,  # inside the 30 ms stall: the host
        50.0 + 2999 * PERIOD + loop_phase,  # the tick before the 4 ms stall: the host
        50.0 + 2000 * PERIOD + loop_phase,  # the canary was on time: the loop's own
        50.0 + 5000 * PERIOD + loop_phase,  # the same
        10.0,  # before the canary ran: cannot be judged
    ]
    r = judge_misses(d, late, misses, period_s=PERIOD)
    assert (r["missed"], r["missed_explained"], r["missed_unexplained"]) == (5, 2, 2)
    assert r["missed_unjudged"] == 1
    lat = r["canary"]["lateness_ms"]
    assert lat["max"] == 30.0
    assert lat["p50"] == pytest.approx(0.2, rel=0.01)
    assert lat["p99"] == pytest.approx(0.2, rel=0.01)
    assert r["canary"]["ticks"] == 6000 and r["canary"]["late_ticks"] == 2
    # No misses: nothing unexplained, percentiles still reported.
    assert judge_misses(d, late, [])["missed_unexplained"] == 0


def test_judge_refuses_misshapen_input() -> None:
    with pytest.raises(ValueError, match="1-d and alike"):
        judge_misses(np.zeros(3), np.zeros(4), [])
    with pytest.raises(ValueError, match="must increase"):
        judge_misses(np.array([1.0, 1.0]), np.zeros(2), [])
    with pytest.raises(ValueError, match="late_ms must be > 0"):
        CanaryMonitor(late_ms=0.0)


def test_monitor_from_batches_equals_the_judge_and_sees_dropped_batches() -> None:
    d, late = _canary_timeline(3000, {700: 0.020})
    misses = [50.0 + 700 * PERIOD + 0.005, 50.0 + 1500 * PERIOD, 50.0 + 2550 * PERIOD]
    mon = CanaryMonitor(period_s=PERIOD)
    for a in range(0, 3000, 100):
        if a == 2500:
            continue  # this batch never arrived: nothing is known about ticks 2500-2599
        mon.add(CanaryBatch(d[a : a + 100], late[a : a + 100]))
    r = mon.judge(misses)
    assert (r["missed_explained"], r["missed_unexplained"], r["missed_unjudged"]) == (1, 1, 1)
    whole = judge_misses(d, late, misses[:2])
    assert mon.judge(misses[:2])["missed_unexplained"] == whole["missed_unexplained"] == 1
    q: queue.Queue[object] = queue.Queue()
    q.put(CanaryBatch(d[:10], late[:10]))
    assert CanaryMonitor().drain(q) == 1


def test_canary_runs_as_its_own_process() -> None:
    """A real spawned process: it ticks and reports; no timing is asserted."""
    canary = CanaryProcess(spin_s=2e-4).start()
    assert canary.pid is not None
    threading.Event().wait(0.4)
    mon = canary.stop()
    assert mon.end is not None and mon.end.ticks > 0
    assert mon.lateness_ms.count == mon.end.ticks
    assert 0.0 <= mon.end.spin_share <= 1.0
    r = mon.judge([])
    assert {"p50", "p99", "max"} <= set(r["canary"]["lateness_ms"])


def test_a_canary_killed_by_a_group_signal_never_hangs_its_stop() -> None:
    """Before: ``kill -TERM -- -PGID`` killed the canary inside its stop event's wait,
    and the server's ``CanaryProcess.stop`` then waited in ``Event.set()`` for good.
    Now the canary ignores the group's SIGTERM (its owner ends it), and a canary that
    dies anyway (SIGKILL) leaves no lock for the stop to wait on."""
    canary = CanaryProcess().start()
    assert canary.pid is not None
    os.kill(canary.pid, signal.SIGTERM)
    threading.Event().wait(0.5)
    assert canary._proc is not None and canary._proc.is_alive()  # it ignored SIGTERM
    os.kill(canary.pid, signal.SIGKILL)
    canary._proc.join(5.0)
    done = threading.Event()
    stopper = threading.Thread(target=lambda: (canary.stop(timeout_s=1.0), done.set()))
    stopper.daemon = True
    stopper.start()
    assert done.wait(30.0), "CanaryProcess.stop hung on a killed canary"
