"""The simulated patient: timing, phase, calibration to reference data, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from controller.sim import gait, normative


def _cycles(rec: gait.GaitRecording, side: int, n: int = 51) -> np.ndarray:
    hs = rec.heel_strike_indices(side)
    out = []
    for a, b in zip(hs[:-1], hs[1:], strict=True):
        src = np.linspace(0, 1, b - a + 1)
        out.append(np.interp(np.linspace(0, 1, n), src, rec.hip_deg[a : b + 1, side]))
    return np.asarray(out)


def _contra_fraction(rec: gait.GaitRecording) -> np.ndarray:
    hl, hr = rec.heel_strike_indices(0), rec.heel_strike_indices(1)
    fr = []
    for a, b in zip(hl[:-1], hl[1:], strict=True):
        inside = hr[(hr > a) & (hr < b)]
        if len(inside):
            fr.append((inside[0] - a) / (b - a))
    return np.asarray(fr)


def test_same_seed_same_recording_and_different_seed_differs() -> None:
    subject = gait.make_subject("hemiplegic", 3)
    seg = [gait.Segment("RA", 0.8, 20.0, incline_deg=5.0)]
    a = gait.simulate(subject, seg, seed=7)
    b = gait.simulate(gait.make_subject("hemiplegic", 3), seg, seed=7)
    c = gait.simulate(subject, seg, seed=8)
    np.testing.assert_array_equal(a.hip_deg, b.hip_deg)
    np.testing.assert_array_equal(a.heel_strike, b.heel_strike)
    assert not np.allclose(a.hip_deg, c.hip_deg)
    assert gait.make_subject("able-bodied", 1) != gait.make_subject("able-bodied", 2)


@pytest.mark.parametrize("population", ["able-bodied", "hemiplegic"])
def test_phase_is_zero_at_heel_strike_and_linear_between(population: str) -> None:
    rec = gait.simulate(gait.make_subject(population, 0), [gait.Segment("LG", 0.8, 30.0)], seed=1)
    assert len(rec) == 3000
    np.testing.assert_allclose(np.diff(rec.time_s), 0.01)
    for side in range(2):
        phase = rec.phase_pct[:, side]
        hs = rec.heel_strike_indices(side)
        assert len(hs) >= 15
        assert np.all(phase[hs] == 0.0)
        assert np.all((phase >= 0) & (phase < 100))
        d = np.diff(phase)
        # Phase only drops at heel strikes, and rises at a constant rate in between.
        assert set(np.flatnonzero(d < 0) + 1) == set(hs[hs > 0])
        for a, b in zip(hs[:-1], hs[1:], strict=True):
            np.testing.assert_allclose(np.diff(phase[a:b]), 100.0 / (b - a), atol=1e-9)


def test_hip_angle_is_continuous_through_strides_and_transitions() -> None:
    segs = [
        gait.Segment("LG", 0.4, 20.0, end_speed_mps=1.2),
        gait.Segment("RA", 1.0, 15.0, incline_deg=10.0),
        gait.Segment("RD", 0.6, 15.0, incline_deg=5.0),
    ]
    rec = gait.simulate(gait.make_subject("able-bodied", 4), segs, seed=2)
    # Fastest normal hip velocity is ~250 deg/s, i.e. 2.5 deg per 10 ms sample.
    assert np.max(np.abs(np.diff(rec.hip_deg, axis=0))) < 3.0
    assert list(dict.fromkeys(rec.task)) == ["LG", "RA", "RD"]
    strides = np.diff(rec.heel_strike_indices(0)) / 100.0
    assert strides[:3].mean() > strides[8:12].mean() + 0.2  # speeding up shortens strides


def test_able_bodied_timing() -> None:
    fr, strides = [], []
    for s in range(8):
        rec = gait.simulate(gait.make_subject("able-bodied", s), [gait.Segment("LG", 1.2, 40)], 0)
        fr.append(_contra_fraction(rec).mean())
        strides.append(np.diff(rec.heel_strike_indices(0)).mean() / 100.0)
    assert abs(np.mean(fr) - 0.5) < 0.02
    # Adults at 1.2 m/s: ~1.0-1.2 s strides (cadence 100-120 steps/min).
    assert 1.0 < np.mean(strides) < 1.25
    assert np.std(strides) > 0.02  # people differ in cadence


def test_hemiplegic_timing_matches_the_paper_emulation() -> None:
    fr, slow, nominal = [], [], []
    for s in range(6):
        subject = gait.make_subject("hemiplegic", s)
        for v, out in ((gait.HEMI_SLOW_MPS, slow), (gait.HEMI_NOMINAL_MPS, nominal)):
            rec = gait.simulate(subject, [gait.Segment("LG", v, 40)], seed=s)
            fr.append(_contra_fraction(rec).mean())
            out.append(np.diff(rec.heel_strike_indices(0)).mean() / 100.0)
        swing_l = 1.0 - subject.left.stance_fraction
        swing_r = 1.0 - subject.right.stance_fraction
        assert swing_r / swing_l == pytest.approx(1.74, abs=0.15)
    assert abs(np.mean(fr) - 0.75) < 0.05
    assert np.mean(slow) == pytest.approx(1.1, rel=0.05)
    assert np.mean(nominal) == pytest.approx(1.4, rel=0.05)


def test_level_ground_population_mean_matches_reference_at_free_speed() -> None:
    table = normative.load_table()
    free = normative.SPEED_CLASSES.index("Free")
    v_free = float(normative.class_speed_mps()[free])
    means = []
    for s in range(24):
        rec = gait.simulate(gait.make_subject("able-bodied", s), [gait.Segment("LG", 1.2, 30)], s)
        means.append(_cycles(rec, 0).mean(axis=0))
    sim = np.asarray(means)
    ref = table.hip_mean_deg[free]
    shape_rms = np.sqrt(np.mean(((sim.mean(0) - sim.mean()) - (ref - ref.mean())) ** 2))
    rom_ratio = np.ptp(sim.mean(0)) / np.ptp(ref)
    assert abs(v_free - 1.2) < 0.05
    assert shape_rms < 1.5
    assert 0.9 < rom_ratio < 1.1
    # Between-subject spread like the reference SD band (~6 deg).
    spread = sim.std(axis=0).mean() / table.hip_sd_deg[free].mean()
    assert 0.6 < spread < 1.4


def test_range_of_motion_grows_with_speed_like_the_reference() -> None:
    roms = []
    for v in (0.2, 0.6, 1.0, 1.4):
        rec = gait.simulate(gait.make_subject("able-bodied", 0), [gait.Segment("LG", v, 40)], 0)
        roms.append(np.ptp(_cycles(rec, 0).mean(0)))
    assert np.all(np.diff(roms) > 1.0)
    table = normative.load_table()
    ref_slope = (np.ptp(table.hip_mean_deg[3]) - np.ptp(table.hip_mean_deg[1])) / (
        normative.class_speed_mps()[3] - normative.class_speed_mps()[1]
    )
    sim_slope = (roms[3] - roms[1]) / 0.8
    assert sim_slope == pytest.approx(ref_slope, rel=0.35)


def test_incline_raises_flexion_at_contact_on_ascent_and_lowers_it_on_descent() -> None:
    subject = gait.make_subject("able-bodied", 5)
    at_contact = {}
    for task, inc in (("LG", 0.0), ("RA", 10.0), ("RD", 10.0)):
        rec = gait.simulate(subject, [gait.Segment(task, 0.8, 40, incline_deg=inc)], 0)
        at_contact[task] = _cycles(rec, 0)[:, 0].mean()
    assert at_contact["RA"] > at_contact["LG"] + 8.0
    assert at_contact["RD"] < at_contact["LG"] - 3.0


def test_hemiplegic_deviation_from_able_bodied_depends_on_task() -> None:
    """The impaired side deviates from able-bodied gait differently per task."""
    hemi, able = gait.make_subject("hemiplegic", 2), gait.make_subject("able-bodied", 2)
    dev = {}
    for task, inc in (("LG", 0.0), ("RA", 5.0), ("RD", 5.0)):
        seg = [gait.Segment(task, 0.6, 40, incline_deg=inc)]
        h = _cycles(gait.simulate(hemi, seg, 0), 1).mean(0)
        a = _cycles(gait.simulate(able, seg, 0), 1).mean(0)
        dev[task] = h - a
    assert np.sqrt(np.mean((dev["RA"] - dev["LG"]) ** 2)) > 0.5
    assert np.sqrt(np.mean((dev["RD"] - dev["LG"]) ** 2)) > 0.3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "XX", "speed_mps": 1.0, "duration_s": 1}, "task must be one of"),
        ({"task": "LG", "speed_mps": 2.0, "duration_s": 1}, "0.2-1.4 m/s"),
        ({"task": "RA", "speed_mps": 0.8, "duration_s": 1, "incline_deg": 0}, "incline"),
        ({"task": "LG", "speed_mps": 0.8, "duration_s": 1, "incline_deg": 5}, "incline 0"),
        ({"task": "LG", "speed_mps": 0.8, "duration_s": 0}, "duration"),
    ],
)
def test_invalid_segments_are_refused_with_a_reason(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gait.Segment(**kwargs)


def test_every_sample_has_a_phase_at_the_slowest_speed_for_many_people() -> None:
    for s in range(40):
        for pop in ("able-bodied", "hemiplegic"):
            rec = gait.simulate(gait.make_subject(pop, s), [gait.Segment("LG", 0.2, 6.0)], s)
            assert np.all(np.isfinite(rec.phase_pct)) and np.all(np.isfinite(rec.hip_deg))
