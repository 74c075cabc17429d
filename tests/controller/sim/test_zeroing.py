"""Zeroing at every donning: the simulated standing reading, the protocol switch, and
the stereotyped protocol left exactly as it was."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.core.config import REPO_ROOT, ConfigError
from controller.research.evaluation import zero_recording
from controller.research.protocol import Zeroing, load_protocol
from controller.sim import gait

PROTOCOLS = REPO_ROOT / "configs" / "protocols"
SEG = [gait.Segment("LG", 0.6, 20.0)]


def _donnings(n: int, residual_sd: float) -> tuple[np.ndarray, np.ndarray]:
    """Per donning and side: the raw constant offset and the one left after zeroing,
    both against the same trial walked with no cuff offset at all."""
    subject = gait.make_subject("hemiplegic", 7)
    clean_subject = replace(
        subject,
        left=replace(subject.left, fit_offset_deg=0.0),
        right=replace(subject.right, fit_offset_deg=0.0),
    )
    raw, left = [], []
    for k in range(n):
        rec = gait.simulate(subject, SEG, seed=k)
        clean = gait.simulate(clean_subject, SEG, seed=k, donning_offset_deg=(0.0, 0.0))
        zeroed = zero_recording(rec, Zeroing(True, residual_sd), seed=1000 + k)
        d_raw = rec.hip_deg - clean.hip_deg
        d_zero = zeroed.hip_deg - clean.hip_deg
        # Both are constant over the trial: an offset, not a change of the gait.
        assert np.ptp(d_raw, axis=0).max() < 1e-9 and np.ptp(d_zero, axis=0).max() < 1e-9
        raw.append(d_raw[0])
        left.append(d_zero[0])
    return np.array(raw), np.array(left)


def test_zeroing_removes_the_per_donning_offset_within_the_residual() -> None:
    raw, left = _donnings(40, gait.ZERO_RESIDUAL_SD_DEG)
    # Raw: the fit offset (constant) plus a new cuff offset per donning (sd 2 deg).
    assert raw.std(axis=0).min() > 1.4 and raw.std(axis=0).max() < 2.8
    # Zeroed: only the standing residual is left, of its stated size, and no mean offset.
    assert np.all(np.abs(left.mean(axis=0)) < 0.5)
    assert left.std(axis=0).min() > 0.7 and left.std(axis=0).max() < 1.35
    # Without a residual, zeroing removes the offsets exactly.
    _, exact = _donnings(5, 0.0)
    np.testing.assert_allclose(exact, 0.0, atol=1e-9)


def test_recording_states_its_sensor_offset_and_a_kept_donning_keeps_it() -> None:
    subject = gait.make_subject("hemiplegic", 3)
    a = gait.simulate(subject, SEG, seed=1, donning_offset_deg=(1.5, -0.5))
    b = gait.simulate(subject, SEG, seed=2, donning_offset_deg=(1.5, -0.5))
    expected = (1.5 + subject.left.fit_offset_deg, -0.5 + subject.right.fit_offset_deg)
    assert a.meta["sensor_offset_deg"] == pytest.approx(expected)
    assert b.meta["sensor_offset_deg"] == a.meta["sensor_offset_deg"]
    # The override changes the offset only: every other stream is the trial's own.
    drawn = gait.simulate(subject, SEG, seed=1)
    shift = np.subtract(drawn.meta["sensor_offset_deg"], a.meta["sensor_offset_deg"])
    np.testing.assert_allclose(drawn.hip_deg - a.hip_deg, np.broadcast_to(shift, a.hip_deg.shape))


def test_protocol_switches_zeroing_on_paper_and_off_on_stereotyped(tmp_path: Path) -> None:
    paper = load_protocol("paper", PROTOCOLS)
    assert paper.zeroing == Zeroing(True, 1.0)
    assert load_protocol("paper-stereotyped", PROTOCOLS).zeroing.enabled is False
    rec = gait.simulate(gait.make_subject("hemiplegic", 1), SEG, seed=0)
    assert zero_recording(rec, Zeroing(False), seed=0) is rec
    bad = tmp_path / "bad.toml"
    text = (PROTOCOLS / "paper.toml").read_text()
    for table, needle in (
        ("[zeroing]\nenabled = 1\n", "enabled must be true or false"),
        ("[zeroing]\nresidual_sd_deg = -1\n", "residual_sd_deg must be in"),
        ("[zeroing]\nresdual = 1\n", "unknown [zeroing] key(s) resdual; accepted"),
    ):
        bad.write_text(text.split("[zeroing]")[0] + table)
        with pytest.raises(ConfigError, match=re.escape(needle)):
            load_protocol(str(bad), PROTOCOLS)


#: The stereotyped protocol's first trial (subject 0, case 0) as the evaluation prepares
#: it, computed with the code before zeroing existed (commit 4d0c77b; rounded to 1e-10
#: deg): with ``[zeroing]`` off the stereotyped protocol must give those angles. Compared
#: to 1e-9 deg, never by hashing float bits: the last bits differ between CPUs and
#: math-library code paths (a SHA-256 of the bits failed on an AMD EPYC and here alike).
STEREOTYPED_FIRST_TRIAL = Path(__file__).parent / "data" / "stereotyped_first_trial_hip_deg.npy"
#: Degrees: far above a last-bit difference (~1e-14 deg at 35 deg), far below any change
#: a modelling edit makes.
REPRODUCE_TOL_DEG = 1e-9


def test_stereotyped_protocol_reproduces_what_it_was() -> None:
    from controller.research.evaluation import _seed_for

    proto = load_protocol("paper-stereotyped", PROTOCOLS)
    subject = gait.make_subject(proto.population, 0, proto.variability)
    trial = proto.case(proto.forgetting[0])[0]
    rec = zero_recording(
        gait.simulate(
            subject, [trial.segment], seed=_seed_for(0, 0, 0), variability=proto.variability
        ),
        proto.zeroing,
        _seed_for(0, 0, 0, 0x2E),
    )
    want = np.load(STEREOTYPED_FIRST_TRIAL)
    assert rec.hip_deg.shape == want.shape
    np.testing.assert_allclose(rec.hip_deg, want, rtol=0.0, atol=REPRODUCE_TOL_DEG)
