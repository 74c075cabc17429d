"""Kinematic labels fused with the other hip's extension maximum (refine_heel_strikes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.control.gait_events import (
    ContraFusion,
    detect_heel_strikes,
    fit_contralateral_offset,
    load_contra_fusion,
    load_heel_strike_offset,
    refine_heel_strikes,
)
from controller.core.config import REPO_ROOT
from controller.sim import gait

OFFSET_FILE = REPO_ROOT / "configs" / "models" / "heel_strike_offset.json"


@pytest.fixture(scope="module")
def fusion() -> ContraFusion:
    shipped = load_contra_fusion(OFFSET_FILE)
    assert shipped is not None
    return shipped


def _walk(population: str, subject: int, speed: float = 1.0) -> gait.GaitRecording:
    seg = [gait.Segment("LG", speed, 60.0)]
    return gait.simulate(gait.make_subject(population, subject), seg, seed=31 + subject)


def _labels(
    hip: NDArray[np.float64], contra: NDArray[np.float64] | None, fusion: ContraFusion
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    det = detect_heel_strikes(hip)
    lab, ready = refine_heel_strikes(
        hip,
        det,
        offset_fraction=load_heel_strike_offset(OFFSET_FILE),
        contra_deg=contra,
        contra_offset_fraction=None if contra is None else fusion.contra_offset_fraction,
        agree_fraction=fusion.agree_fraction if contra is not None else 0.0,
    )
    return det, lab, ready


def _mean_error(labels: NDArray[np.int64], truth: NDArray[np.int64]) -> float:
    """Mean (label - nearest true heel strike), samples, over labels inside the walk."""
    near = truth[np.argmin(np.abs(truth[None, :] - labels[:, None]), axis=1)]
    err = labels - near
    return float(np.mean(err[np.abs(err) < 30]))


def test_the_shipped_fusion_is_the_able_bodied_fit_and_bad_files_are_refused(
    tmp_path: Path, fusion: ContraFusion
) -> None:
    # Peak hip extension of the trailing side comes just after the other foot's contact
    # (Perry & Burnfield 2010): a small negative interval; the gate is a few % of a stride.
    assert -0.1 < fusion.contra_offset_fraction < 0.0
    assert 0.05 < fusion.agree_fraction < 0.3
    assert load_contra_fusion(tmp_path / "missing.json") is None
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"offset_fraction": 0.07}))
    assert load_contra_fusion(plain) is None  # an older file: flexion maximum alone
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"offset_fraction": 0.07, "contra_offset_fraction": "x"}))
    with pytest.raises(ValueError, match="agree_fraction"):
        load_contra_fusion(bad)
    bad.write_text(json.dumps({"contra_offset_fraction": 0.0, "agree_fraction": 0.7}))
    with pytest.raises(ValueError, match="agree_fraction"):
        load_contra_fusion(bad)


def test_fit_on_able_bodied_gait_and_refuses_data_without_gait() -> None:
    rec = _walk("able-bodied", 2)
    triples = [
        (rec.hip_deg[:, s], rec.hip_deg[:, 1 - s], rec.heel_strike_indices(s)) for s in (0, 1)
    ]
    fit = fit_contralateral_offset(triples, load_heel_strike_offset(OFFSET_FILE))
    assert -0.1 < fit["contra_offset_fraction"] < 0.02 and fit["contra_n"] > 60
    assert 0.0 < fit["agree_fraction"] < 0.3
    with pytest.raises(ValueError, match="contralateral"):
        fit_contralateral_offset([(np.zeros(500), np.zeros(500), np.array([10, 200, 400]))], 0.07)


def test_a_bias_of_the_flexion_maximum_is_halved_by_the_fusion(fusion: ContraFusion) -> None:
    """Known heel strikes; this side's curve delayed by 8 samples (a flexion maximum that
    comes late for this person and task, the bias the issue measured): the flexion-maximum
    label moves by the whole delay, the fused one by half of it (the other hip's
    extension maximum has not moved)."""
    k = 8
    plain_moved, fused_moved = [], []
    for subject in range(3):
        rec = _walk("able-bodied", subject)
        for s in (0, 1):
            truth = rec.heel_strike_indices(s)
            hip = np.concatenate([np.full(k, rec.hip_deg[0, s]), rec.hip_deg[:-k, s]])
            contra = rec.hip_deg[:, 1 - s]
            _, plain, _ = _labels(rec.hip_deg[:, s], None, fusion)
            _, plain_late, _ = _labels(hip, None, fusion)
            _, fused, _ = _labels(rec.hip_deg[:, s], contra, fusion)
            _, fused_late, _ = _labels(hip, contra, fusion)
            plain_moved.append(_mean_error(plain_late, truth) - _mean_error(plain, truth))
            fused_moved.append(_mean_error(fused_late, truth) - _mean_error(fused, truth))
    assert np.mean(plain_moved) == pytest.approx(k, abs=1.0)
    assert np.mean(fused_moved) == pytest.approx(k / 2, abs=1.0)


def test_fusion_narrows_the_spread_of_the_per_trial_bias_in_symmetric_gait(
    fusion: ContraFusion,
) -> None:
    """Able-bodied subjects outside the fit's (validation namespace, 1000+): the per-trial
    bias of the fused label spreads less than the flexion maximum's."""
    plain_bias, fused_bias = [], []
    for subject in range(1000, 1006):
        rec = _walk("able-bodied", subject, speed=0.8)
        for s in (0, 1):
            truth = rec.heel_strike_indices(s)
            stride = float(np.mean(np.diff(truth)))
            _, plain, _ = _labels(rec.hip_deg[:, s], None, fusion)
            _, fused, _ = _labels(rec.hip_deg[:, s], rec.hip_deg[:, 1 - s], fusion)
            plain_bias.append(_mean_error(plain, truth) / stride)
            fused_bias.append(_mean_error(fused, truth) / stride)
    assert np.sqrt(np.mean(np.square(fused_bias))) < np.sqrt(np.mean(np.square(plain_bias)))


def test_the_gate_keeps_the_flexion_maximum_where_the_sides_are_out_of_able_bodied_timing(
    fusion: ContraFusion,
) -> None:
    rec = _walk("able-bodied", 4)
    hip = rec.hip_deg[:, 0]
    quarter = round(0.25 * float(np.mean(np.diff(rec.heel_strike_indices(0)))))
    late = np.concatenate([np.full(quarter, rec.hip_deg[0, 1]), rec.hip_deg[:-quarter, 1]])
    _, plain, _ = _labels(hip, None, fusion)
    _, fused, _ = _labels(hip, late, fusion)
    _, timed, _ = _labels(hip, rec.hip_deg[:, 1], fusion)
    assert np.mean(fused == plain) > 0.9  # a quarter stride off: not fused
    assert np.mean(timed != plain) > 0.5  # in able-bodied timing: fused


def test_fused_labels_are_ready_after_their_trigger_and_use_no_later_sample(
    fusion: ContraFusion,
) -> None:
    rec = _walk("hemiplegic", 3, 0.6)
    hip, contra = rec.hip_deg[:, 1], rec.hip_deg[:, 0]
    det, lab, ready = _labels(hip, contra, fusion)
    assert len(lab) == len(ready) == len(det) > 20
    assert np.all(ready >= det) and np.all(ready >= lab)
    for k in (5, len(det) // 2, len(det) - 3):
        h2, c2 = hip.copy(), contra.copy()
        h2[ready[k] + 1 :] += 25.0
        c2[ready[k] + 1 :] -= 25.0
        _, again, _ = _labels(h2, c2, fusion)
        assert again[k] == lab[k]
        # What the loop does: the samples up to ``ready`` alone give the same label.
        cut = ready[k] + 1
        _, short, _ = _labels(hip[:cut], contra[:cut], fusion)
        assert short[k] == lab[k]


def test_bad_fusion_input_is_refused_naming_it() -> None:
    hip = np.zeros(300)
    det = np.array([150])
    with pytest.raises(ValueError, match="contra_deg must have the shape"):
        refine_heel_strikes(hip, det, contra_deg=np.zeros(299), contra_offset_fraction=-0.04)
    with pytest.raises(ValueError, match="contra_offset_fraction"):
        refine_heel_strikes(hip, det, contra_deg=np.zeros(300))
    with pytest.raises(ValueError, match="contra_offset_fraction"):
        refine_heel_strikes(hip, det, contra_deg=np.zeros(300), contra_offset_fraction=0.6)
    with pytest.raises(ValueError, match="agree_fraction"):
        refine_heel_strikes(
            hip, det, contra_deg=np.zeros(300), contra_offset_fraction=-0.04, agree_fraction=0.0
        )


def test_evaluation_kinematic_labels_use_the_fusion_and_calibrated_ones_do_not(
    fusion: ContraFusion,
) -> None:
    from controller.research.evaluation import Baseline, heel_strike_labels

    models_dir = REPO_ROOT / "configs" / "models"
    assert Baseline.load(models_dir, contra_fusion=True).contra_fusion == fusion
    assert Baseline.load(models_dir).contra_fusion is None  # [heel_strikes] default: off
    recs = [_walk("able-bodied", 5, 0.8)]
    off = load_heel_strike_offset(OFFSET_FILE)
    _, plain, _ = heel_strike_labels(recs, "kinematic", (off, off), 0)
    _, fused, _ = heel_strike_labels(recs, "kinematic", (off, off), 0, fusion=fusion)
    _, calib, _ = heel_strike_labels(recs, "kinematic-calibrated", (off, off), 0, fusion=fusion)
    assert plain is not None and fused is not None and calib is not None
    _, expected, _ = _labels(recs[0].hip_deg[:, 0], recs[0].hip_deg[:, 1], fusion)
    np.testing.assert_array_equal(fused[0][0], expected)
    assert not np.array_equal(fused[0][0], plain[0][0])
    np.testing.assert_array_equal(calib[0][0], plain[0][0])


def test_the_clinic_loop_fuses_only_when_configured_and_never_with_a_calibration(
    fusion: ContraFusion,
) -> None:
    from dataclasses import replace

    from controller.core.config import load_config
    from controller.core.messages import TrialPlan
    from controller.core.tables import HeelStrikeSource
    from controller.runtime.controller_process import label_fusion

    cfg = load_config()
    assert cfg.heel_strikes.contralateral_fusion is False
    on = replace(cfg, heel_strikes=replace(cfg.heel_strikes, contralateral_fusion=True))
    from controller.core.spec import TrialSpec
    from controller.core.tasks import Task

    plan = TrialPlan(1, TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.KINEMATIC), 10.0)
    assert label_fusion(cfg, plan) is None
    assert label_fusion(on, plan) == fusion
    assert label_fusion(on, replace(plan, heel_strike_calibration=(0.05, 0.06))) is None
    assert (
        label_fusion(
            on, replace(plan, spec=replace(plan.spec, heel_strikes=HeelStrikeSource.FOOTSWITCH))
        )
        is None
    )
