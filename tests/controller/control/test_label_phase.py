"""The phase error against the heel-strike labels (what a clinic has without truth)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.control.stats import LabelPhaseError


def _walk(err: LabelPhaseError, cycle_ticks: int, cycles: int, offset_pct: float) -> int:
    """Estimates that lead the labels by ``offset_pct``; a heel strike every cycle."""
    tick = 0
    for _ in range(cycles):
        start = tick
        for k in range(cycle_ticks):
            est = (100.0 * k / cycle_ticks + offset_pct) % 100.0
            err.push(tick, est, est)
            tick += 1
        for side in (0, 1):
            if start > 0 or cycles == 1:
                err.cycle(side, start, tick, tick)
    return tick


def test_label_error_is_the_estimate_against_linear_labels() -> None:
    err = LabelPhaseError(rate_hz=100.0, capacity=800)
    _walk(err, cycle_ticks=110, cycles=30, offset_pct=4.0)
    s = err.summary()
    # A 4 % lead everywhere (the wrap from 99 % to 3 % counts as 4 %, not 96 %).
    assert s["rmse_pct"] == pytest.approx(4.0, abs=1e-6)
    assert s["late_rmse_pct"] == pytest.approx(4.0, abs=1e-6)
    assert s["cycles"] == {"left": 29, "right": 29}


def test_late_window_follows_the_latest_cycles_and_cycles_count_once() -> None:
    err = LabelPhaseError(rate_hz=100.0, capacity=800, window_s=5.0)
    tick = 0
    for c in range(40):
        offset = 10.0 if c < 20 else 1.0
        start = tick
        for k in range(100):
            err.push(tick, (k + offset) % 100.0, np.nan)
            tick += 1
        err.cycle(0, start, tick, tick)
        err.cycle(0, start, tick, tick)  # the same cycle again: not counted twice
    s = err.summary()
    assert s["cycles"]["left"] == 40 and s["cycles"]["right"] == 0
    assert s["late_rmse_pct"] == pytest.approx(1.0, abs=1e-6)
    assert s["rmse_pct"] == pytest.approx(np.sqrt((20 * 100 + 20 * 1) / 40), abs=1e-3)


def test_no_labels_no_figure() -> None:
    err = LabelPhaseError(rate_hz=100.0, capacity=800)
    for t in range(300):
        err.push(t, 50.0, 50.0)
    assert err.summary()["rmse_pct"] is None
    # a cycle older than the ring is not scored (its estimates are overwritten)
    err.cycle(0, 0, 100, 2000)
    assert err.summary()["rmse_pct"] is None
