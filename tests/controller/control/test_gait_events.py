"""Kinematic heel strikes: the hip-encoder detector against the simulator's force plate."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from controller.control.gait_events import (
    KinematicHeelStrikeDetector,
    TimingError,
    detect_heel_strikes,
    timing_error,
)
from controller.sim import gait

RATE_HZ = 100.0
# Slow and fast ends of each task's range, and an incline inside the simulator's range.
SPEEDS = {"LG": (0.3, 1.3), "RA": (0.5, 1.0), "RD": (0.5, 1.0)}
INCLINE_DEG = {"LG": 0.0, "RA": 7.5, "RD": 7.5}


def _stream(hip_deg: np.ndarray, **options: float) -> np.ndarray:
    det = KinematicHeelStrikeDetector(RATE_HZ, **options)
    return np.flatnonzero([det.push(float(v)) for v in hip_deg])


def _pooled(results: list[TimingError]) -> dict[str, float]:
    """Counts summed, mean and SD over every matched event of all trials."""
    n = np.array([r["matched"] for r in results], dtype=float)
    m = np.array([r["mean_ms"] for r in results])
    s = np.array([r["sd_ms"] for r in results])
    mean = float((n * m).sum() / n.sum())
    var = (((n - 1) * s**2).sum() + (n * (m - mean) ** 2).sum()) / (n.sum() - 1)
    matched = float(n.sum())
    fp = float(sum(r["false_positives"] for r in results))
    return {
        "mean_ms": mean,
        "sd_ms": float(math.sqrt(var)),
        "matched_frac": matched / sum(r["n_true"] for r in results),
        "fp_frac": fp / (matched + fp),
    }


def _walk(population: str, subject: int, segments: list[gait.Segment]) -> gait.GaitRecording:
    return gait.simulate(gait.make_subject(population, subject), segments, seed=100 + subject)


def test_offline_detection_equals_pushing_sample_by_sample() -> None:
    rec = _walk("hemiplegic", 2, [gait.Segment("LG", 0.8, 30.0)])
    x = rec.hip_deg[:, 1].copy()
    x[500:520] = np.nan  # a dropout inside the trial
    x[1500] = np.inf
    for options in ({}, {"lead_fraction": 0.1}):
        offline = detect_heel_strikes(x, RATE_HZ, **options)
        assert offline.dtype == np.int64
        assert len(offline) > 15
        np.testing.assert_array_equal(offline, _stream(x, **options))


def test_reset_forgets_everything() -> None:
    rec = _walk("able-bodied", 1, [gait.Segment("LG", 1.0, 20.0)])
    x = rec.hip_deg[:, 0]
    det = KinematicHeelStrikeDetector(RATE_HZ)
    first = [det.push(float(v)) for v in x]
    det.reset()
    again = [det.push(float(v)) for v in x]
    assert first == again
    assert sum(first) > 10


@pytest.mark.parametrize("population", gait.POPULATIONS)
@pytest.mark.parametrize("task", gait.TASKS)
def test_matches_force_plate_across_populations_tasks_and_speeds(
    population: str, task: str, record_property: Callable[[str, object], None]
) -> None:
    results = []
    for subject in (0, 1):
        for speed in SPEEDS[task]:
            seg = gait.Segment(task, speed, 60.0, incline_deg=INCLINE_DEG[task])
            rec = _walk(population, subject, [seg])
            for side in (0, 1):
                detected = detect_heel_strikes(rec.hip_deg[:, side], RATE_HZ)
                results.append(timing_error(detected, rec.heel_strike_indices(side), RATE_HZ))
    pooled = _pooled(results)
    record_property("timing_error", pooled)
    # The misses that remain are the first heel strike of a trial (the adaptive levels
    # still settling) and one in the last few samples (declared after the peak).
    assert pooled["matched_frac"] >= 0.95, pooled
    assert pooled["fp_frac"] <= 0.05, pooled
    # Bias and spread are reported, not tuned; these bounds only catch a broken detector
    # (the same order as the reported thigh-IMU figure, -41 +- 20 ms).
    assert abs(pooled["mean_ms"]) < 150.0, pooled
    assert pooled["sd_ms"] < 120.0, pooled


@pytest.mark.parametrize("population", gait.POPULATIONS)
@pytest.mark.parametrize(("start", "end"), [(0.4, 1.3), (1.3, 0.4)])
def test_follows_a_speed_transition(population: str, start: float, end: float) -> None:
    rec = _walk(population, 3, [gait.Segment("LG", start, 60.0, end_speed_mps=end)])
    for side in (0, 1):
        det = KinematicHeelStrikeDetector(RATE_HZ)
        detected = np.flatnonzero([det.push(float(v)) for v in rec.hip_deg[:, side]])
        truth = rec.heel_strike_indices(side)
        te = timing_error(detected, truth, RATE_HZ)
        assert te["matched"] >= 0.95 * te["n_true"], te
        assert te["false_positives"] <= 0.05 * te["n_detected"], te
        # The stride estimate (behind the refractory period) has followed the change.
        true_stride_s = float(np.mean(np.diff(truth[-4:]))) / RATE_HZ
        assert det.stride_s == pytest.approx(true_stride_s, rel=0.1)


def test_follows_task_changes_within_a_trial() -> None:
    # Ramps entered and left from level ground, as on a treadmill or a ramp course.
    segments = [
        gait.Segment("LG", 1.0, 15.0),
        gait.Segment("RA", 0.8, 15.0, incline_deg=10.0),
        gait.Segment("LG", 0.8, 15.0),
        gait.Segment("RD", 0.6, 15.0, incline_deg=10.0),
        gait.Segment("LG", 0.8, 15.0),
    ]
    for population in gait.POPULATIONS:
        rec = _walk(population, 2, segments)
        for side in (0, 1):
            te = timing_error(
                detect_heel_strikes(rec.hip_deg[:, side], RATE_HZ),
                rec.heel_strike_indices(side),
                RATE_HZ,
            )
            assert te["matched"] >= 0.95 * te["n_true"], te
            assert te["false_positives"] <= 0.05 * te["n_detected"], te


def test_non_finite_input_never_crashes_or_fires_and_walking_is_found_again() -> None:
    rec = _walk("able-bodied", 0, [gait.Segment("LG", 1.0, 60.0)])
    x = rec.hip_deg[:, 0].copy()
    rng = np.random.default_rng(0)
    bad = rng.choice(len(x), size=300, replace=False)
    x[bad] = rng.choice([np.nan, np.inf, -np.inf, 1e6], size=len(bad))
    x[2000:2100] = np.nan  # a 1 s dropout: longer than max_gap_s, so a restart
    det = KinematicHeelStrikeDetector(RATE_HZ)
    fired = np.array([det.push(float(v)) for v in x])
    assert not fired[bad].any()
    assert not fired[2000:2100].any()
    truth = rec.heel_strike_indices(0)
    te = timing_error(np.flatnonzero(fired), truth, RATE_HZ)
    assert te["matched"] >= 0.9 * te["n_true"], te
    assert te["false_positives"] <= 2, te
    # Nothing but bad samples: nothing at all.
    det.reset()
    assert not any(det.push(v) for v in [math.nan, math.inf, -math.inf] * 500)


def test_standing_and_flat_signals_produce_no_heel_strikes() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(6000) / RATE_HZ
    signals = {
        "constant": np.full(6000, 12.0),
        "constant at zero": np.zeros(6000),
        "noise": 5.0 + 0.4 * rng.standard_normal(6000),
        # Postural sway and weight shifting: slow, a degree or two.
        "sway": 8.0 + 1.5 * np.sin(2 * np.pi * 0.3 * t) + 0.2 * rng.standard_normal(6000),
        "drift": 3.0 + np.cumsum(0.02 * rng.standard_normal(6000)),
    }
    for name, x in signals.items():
        assert len(detect_heel_strikes(x, RATE_HZ)) == 0, name


def test_stops_firing_when_walking_stops_and_resumes_after() -> None:
    rec = _walk("hemiplegic", 4, [gait.Segment("LG", 1.0, 20.0)])
    walk = rec.hip_deg[:, 1]
    rng = np.random.default_rng(2)
    stand = 20.0 + 0.3 * rng.standard_normal(3000)  # standing with the hip flexed
    x = np.concatenate([walk, stand, walk])
    detected = detect_heel_strikes(x, RATE_HZ)
    n = len(walk)
    # The first swing-like rise into standing may still count; none after it.
    assert np.sum((detected >= n + 150) & (detected < n + 3000)) == 0
    truth = rec.heel_strike_indices(1)
    second = detected[detected >= n + 3000] - (n + 3000)
    te = timing_error(second, truth, RATE_HZ)
    assert te["matched"] >= te["n_true"] - 2, te


def test_timing_error_pairs_one_to_one_within_the_window() -> None:
    truth = np.array([100, 200, 300, 400])
    # 95 and 104 both lie within 300 ms of 100: the closer one is its pair and the other
    # a false positive; 460 is 600 ms from 400, outside the window.
    detected = np.array([95, 104, 210, 460, 700])
    te = timing_error(detected, truth, RATE_HZ, max_match_s=0.3)
    assert (te["matched"], te["missed"], te["false_positives"]) == (2, 2, 3)
    assert (te["n_true"], te["n_detected"]) == (4, 5)
    np.testing.assert_allclose(te["mean_ms"], (40.0 + 100.0) / 2)
    wide = timing_error(detected, truth, RATE_HZ, max_match_s=0.7)
    assert (wide["matched"], wide["missed"], wide["false_positives"]) == (3, 1, 2)


def test_timing_error_signs_and_empty_inputs() -> None:
    te = timing_error(np.array([98, 205]), np.array([100, 200]), RATE_HZ)
    assert te["matched"] == 2 and te["missed"] == 0 and te["false_positives"] == 0
    np.testing.assert_allclose(te["mean_ms"], (-20.0 + 50.0) / 2)
    np.testing.assert_allclose(te["sd_ms"], np.std([-20.0, 50.0], ddof=1))
    np.testing.assert_allclose(te["mean_abs_ms"], 35.0)
    none = timing_error(np.array([], dtype=np.int64), np.array([100, 200]), RATE_HZ)
    assert none["matched"] == 0 and none["missed"] == 2 and math.isnan(none["mean_ms"])
    extra = timing_error(np.array([100, 900]), np.array([], dtype=np.int64), RATE_HZ)
    assert extra["false_positives"] == 2 and extra["n_detected"] == 2


@pytest.mark.parametrize(
    "options",
    [
        {"rate_hz": 0.0},
        {"cutoff_hz": 60.0},
        {"min_stride_s": 2.0, "initial_stride_s": 1.0},
        {"lead_fraction": 0.6},
        {"level_tau_strides": 0.0},
    ],
)
def test_rejects_inconsistent_settings(options: dict[str, float]) -> None:
    rest = dict(options)
    rate = rest.pop("rate_hz", RATE_HZ)
    with pytest.raises(ValueError):
        KinematicHeelStrikeDetector(rate, **rest)


def test_offline_rejects_two_dimensional_input() -> None:
    with pytest.raises(ValueError, match="shape"):
        detect_heel_strikes(np.zeros((10, 2)), RATE_HZ)
