"""Patient variability of the simulator: each source does what its docstring says."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.core.config import REPO_ROOT, ConfigError
from controller.research.protocol import load_protocol
from controller.sim import gait

NONE = gait.NO_VARIABILITY
SEG = [gait.Segment("LG", 0.6, 240.0)]


def _pair(source: gait.Variability, population: str = "hemiplegic", seed: int = 1) -> tuple:
    subj_off = gait.make_subject(population, 4, NONE)
    subj_on = gait.make_subject(population, 4, source)
    return gait.simulate(subj_off, SEG, seed, variability=NONE), gait.simulate(
        subj_on, SEG, seed, variability=source
    )


def test_everything_off_changes_nothing_else_in_the_recording() -> None:
    off, on = _pair(replace(NONE, redon_sd_deg=2.0))
    np.testing.assert_array_equal(off.heel_strike, on.heel_strike)
    np.testing.assert_array_equal(off.phase_pct, on.phase_pct)


def test_redonning_is_a_constant_offset_per_side_that_changes_between_trials() -> None:
    src = replace(NONE, redon_sd_deg=2.0)
    off, on = _pair(src)
    diff = on.hip_deg - off.hip_deg
    assert np.allclose(diff, diff[0], atol=1e-9)
    offsets = []
    subject = gait.make_subject("hemiplegic", 4, NONE)
    for seed in range(40):
        a = gait.simulate(subject, [gait.Segment("LG", 0.6, 5.0)], seed, variability=src)
        b = gait.simulate(subject, [gait.Segment("LG", 0.6, 5.0)], seed, variability=NONE)
        offsets.append((a.hip_deg - b.hip_deg)[0])
    assert np.std(offsets) == pytest.approx(2.0, rel=0.3)


def test_posture_drift_is_slow_common_to_both_hips_and_of_the_stated_size() -> None:
    src = replace(NONE, posture_drift_sd_deg=1.5, posture_drift_tau_s=60.0)
    off, on = _pair(src)
    drift = on.hip_deg - off.hip_deg
    np.testing.assert_allclose(drift[:, 0], drift[:, 1])
    # Slow: one second changes it by a small fraction of its size.
    step = np.abs(np.diff(drift[::100, 0])).mean()
    assert step < 0.25 * drift[:, 0].std() + 0.05
    sds = []
    subject = gait.make_subject("hemiplegic", 4, NONE)
    for seed in range(30):
        a = gait.simulate(subject, [gait.Segment("LG", 0.6, 5.0)], seed, variability=src)
        b = gait.simulate(subject, [gait.Segment("LG", 0.6, 5.0)], seed, variability=NONE)
        sds.append((a.hip_deg - b.hip_deg)[0, 0])
    assert np.std(sds) == pytest.approx(1.5, rel=0.35)


def _contra(rec: gait.GaitRecording) -> np.ndarray:
    hl, hr = rec.heel_strike_indices(0), rec.heel_strike_indices(1)
    out = []
    for a, b in zip(hl[:-1], hl[1:], strict=True):
        inside = hr[(hr > a) & (hr < b)]
        if len(inside):
            out.append((inside[0] - a) / (b - a))
    return np.asarray(out)


def test_paced_asynchrony_widens_the_impaired_heel_strike_timing_only_when_paced() -> None:
    off, on = _pair(replace(NONE, pacing_async_sd=0.03, pacing_async_ar=0.5))
    c_off, c_on = _contra(off), _contra(on)
    assert np.std(c_off) < 0.02 and 0.025 < np.std(c_on) < 0.045
    assert abs(np.mean(c_on) - 0.75) < 0.02
    lag1 = np.corrcoef(c_on[:-1], c_on[1:])[0, 1]
    assert 0.25 < lag1 < 0.7
    a_off, a_on = _pair(replace(NONE, pacing_async_sd=0.03), "able-bodied")
    np.testing.assert_array_equal(a_off.heel_strike, a_on.heel_strike)


def _rom(subject: gait.Subject, side: int, v: float, src: gait.Variability) -> float:
    rec = gait.simulate(subject, [gait.Segment("LG", v, 40.0)], 0, variability=src)
    hs = rec.heel_strike_indices(side)
    cyc = [
        np.interp(np.linspace(0, 1, 51), np.linspace(0, 1, b - a + 1), rec.hip_deg[a : b + 1, side])
        for a, b in zip(hs[:-1], hs[1:], strict=True)
    ]
    return float(np.ptp(np.mean(cyc, axis=0)))


def test_impaired_side_gains_less_excursion_with_speed() -> None:
    src = replace(NONE, speed_asymmetry=True)
    subject = gait.make_subject("hemiplegic", 4, src)
    assert subject.impaired_speed_gain < 1.0
    gain_imp = _rom(subject, 1, 1.0, src) - _rom(subject, 1, 0.6, src)
    gain_unimp = _rom(subject, 0, 1.0, src) - _rom(subject, 0, 0.6, src)
    assert gain_imp < subject.impaired_rom_scale * gain_unimp


def test_severity_spreads_patients_and_drives_their_impairments_together() -> None:
    subjects = [gait.make_subject("hemiplegic", s) for s in range(40)]
    z = np.array([s.severity for s in subjects])
    deficit = np.array([s.extension_deficit_deg for s in subjects])
    rom = np.array([s.impaired_rom_scale for s in subjects])
    narrow = np.array(
        [gait.make_subject("hemiplegic", s, NONE).extension_deficit_deg for s in range(40)]
    )
    assert np.std(deficit) > 1.5 * np.std(narrow)
    assert np.corrcoef(z, deficit)[0, 1] > 0.9 and np.corrcoef(z, rom)[0, 1] < -0.9
    # The paper's emulated timing is untouched by severity.
    assert all(
        s.contra_hs_fraction == gait.make_subject("hemiplegic", i, NONE).contra_hs_fraction
        for i, s in enumerate(subjects)
    )


def test_bad_variability_values_are_refused_with_the_accepted_range() -> None:
    with pytest.raises(ValueError, match="redon_sd_deg must be in"):
        gait.Variability(redon_sd_deg=-1.0)
    with pytest.raises(ValueError, match="pacing_async_ar"):
        gait.Variability(pacing_async_ar=1.0)


def test_protocol_reads_its_variability_table(tmp_path: Path) -> None:
    protocols = REPO_ROOT / "configs" / "protocols"
    assert load_protocol("paper", protocols).variability == gait.DEFAULT_VARIABILITY
    assert load_protocol("paper-stereotyped", protocols).variability == NONE
    text = (protocols / "paper.toml").read_text()
    good = tmp_path / "p.toml"
    good.write_text(text + "\n[variability]\nnone = true\nredon_sd_deg = 3.0\n")
    assert load_protocol(str(good), protocols).variability == replace(NONE, redon_sd_deg=3.0)
    bad = tmp_path / "b.toml"
    bad.write_text(text + "\n[variability]\ndrift = 1.0\n")
    with pytest.raises(ConfigError, match="unknown \\[variability\\] key"):
        load_protocol(str(bad), protocols)
