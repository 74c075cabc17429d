"""The simulated patient stops, stands, walks on, trips and follows the belt speed."""

from __future__ import annotations

import numpy as np
import pytest

from controller.core.events import TrialEvent
from controller.sim import gait
from controller.sim.events import SWAY_SD_DEG, TRIP_EXTRA_FLEXION_DEG

SUBJECT = gait.make_subject("hemiplegic", 3)
SEG = [gait.Segment("LG", 1.0, 40.0)]


def _sim(*events: TrialEvent, seed: int = 1) -> gait.GaitRecording:
    return gait.simulate(SUBJECT, SEG, seed=seed, events=events)


def test_without_events_the_recording_is_the_steady_walk_exactly() -> None:
    a = gait.simulate(SUBJECT, SEG, seed=1)
    b = _sim()
    assert np.array_equal(a.hip_deg, b.hip_deg)
    assert np.array_equal(a.heel_strike, b.heel_strike)
    assert "walking" not in b.meta


def test_a_stop_ends_in_two_steps_then_the_patient_stands_without_steps() -> None:
    rec = _sim(TrialEvent(12.0, "stop"), TrialEvent(20.0, "walk"))
    (win,) = rec.meta["event_windows"]
    k_s, last, resume = win["at"], win["last_heel_strike"], win["resume"]
    # Termination: the two steps after the cue (Jian et al. 1993), the last one its end.
    steps = np.flatnonzero(rec.heel_strike[k_s + 1 : last + 1].any(axis=1))
    assert len(steps) == 2
    assert resume == 2000
    standing = slice(last + 1, resume)
    assert not rec.heel_strike[standing].any()
    assert not rec.meta["walking"][standing].any()
    assert np.isnan(rec.phase_pct[standing]).all()
    # Quiet stance at the standing posture (the donning's sensor offsets) with sway.
    posture = np.asarray(rec.meta["sensor_offset_deg"])
    hips = rec.hip_deg[last + 50 : resume]
    assert np.abs(hips.mean(axis=0) - posture).max() < 1.5
    assert 0.3 * SWAY_SD_DEG < hips.std(axis=0).min() < 3 * SWAY_SD_DEG
    # Walking resumes: steps again, the phase defined from each side's first heel strike.
    after = rec.heel_strike[resume:]
    assert after[:, 0].sum() > 10 and after[:, 1].sum() > 10
    first = [resume + int(np.flatnonzero(after[:, s])[0]) for s in range(2)]
    for s in range(2):
        assert np.isfinite(rec.phase_pct[first[s] :, s]).all()
    assert rec.hip_deg[resume + 300 :].std(axis=0).min() > 5.0


def test_the_recording_before_the_first_event_is_the_steady_walk() -> None:
    steady = gait.simulate(SUBJECT, SEG, seed=1)
    rec = _sim(TrialEvent(15.0, "stop"), TrialEvent(20.0, "walk"))
    k = 1500
    assert np.array_equal(rec.hip_deg[:k], steady.hip_deg[:k])
    assert np.array_equal(rec.heel_strike[:k], steady.heel_strike[:k])


@pytest.mark.parametrize("at_s", [10.3, 10.9, 11.4, 12.0, 12.6])
def test_a_trip_perturbs_one_swing_with_a_published_recovery(at_s: float) -> None:
    steady = gait.simulate(SUBJECT, SEG, seed=1)
    rec = _sim(TrialEvent(at_s, "trip"))
    (win,) = rec.meta["event_windows"]
    s, k = win["side"], win["at"]
    assert win["strategy"] in ("elevating", "lowering")
    diff = rec.hip_deg[:, s] - steady.hip_deg[:, s]
    assert np.abs(diff[:k]).max() == 0.0  # nothing before the trip
    if win["strategy"] == "elevating":
        assert diff[k : win["stop"]].max() > 0.5 * TRIP_EXTRA_FLEXION_DEG
    else:
        assert diff[k : win["stop"]].min() < -5.0
    # The rhythm is kept: the heel strikes after the recovery stride are the steady ones.
    later = slice(win["stop"] + 200, None)
    assert np.array_equal(rec.heel_strike[later], steady.heel_strike[later])
    # The other side is untouched.
    assert np.array_equal(rec.hip_deg[:, 1 - s], steady.hip_deg[:, 1 - s])


def test_a_belt_speed_change_changes_the_stride() -> None:
    rec = _sim(TrialEvent(15.0, "speed", speed_mps=0.6))
    hs = rec.heel_strike_indices(0)
    before = np.diff(hs[hs < 1400]).mean() / 100.0
    after = np.diff(hs[hs > 1800]).mean() / 100.0
    assert before == pytest.approx(float(gait.hemiplegic_stride_s(1.0)), rel=0.1)
    assert after == pytest.approx(float(gait.hemiplegic_stride_s(0.6)), rel=0.1)
    assert rec.speed_mps[1000] == pytest.approx(1.0)
    assert rec.speed_mps[2500] == pytest.approx(0.6)


def test_a_speed_outside_the_task_range_is_refused() -> None:
    with pytest.raises(ValueError, match="speed for RA must be 0.4-1.0 m/s"):
        gait.simulate(
            SUBJECT,
            [gait.Segment("RA", 0.6, 20.0, incline_deg=5.0)],
            seed=1,
            events=(TrialEvent(5.0, "speed", speed_mps=1.3),),
        )
