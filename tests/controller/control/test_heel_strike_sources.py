"""Heel strikes without a force plate: non-causal label timing, the offset, a footswitch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.control.gait_events import (
    FootswitchModel,
    detect_heel_strikes,
    fit_heel_strike_offset,
    load_heel_strike_offset,
    refine_heel_strikes,
    timing_error,
)
from controller.core.config import REPO_ROOT
from controller.sim import gait


def _walk(population: str, subject: int, speed: float = 1.0) -> gait.GaitRecording:
    seg = [gait.Segment("LG", speed, 60.0)]
    return gait.simulate(gait.make_subject(population, subject), seg, seed=7 + subject)


def test_refined_labels_use_only_the_past_and_are_never_after_their_trigger() -> None:
    rec = _walk("able-bodied", 1)
    hip = rec.hip_deg[:, 0]
    det = detect_heel_strikes(hip)
    labels, ready = refine_heel_strikes(hip, det, offset_fraction=0.08)
    assert len(labels) == len(ready) == len(det)
    assert np.all(ready >= det) and np.all(ready >= labels)
    # Changing every sample after a trigger leaves that trigger's label unchanged.
    k = len(det) // 2
    future = hip.copy()
    future[det[k] + 1 :] += 25.0
    lab2, _ = refine_heel_strikes(future, det, offset_fraction=0.08)
    assert lab2[k] == labels[k]


def test_refinement_removes_the_confirmation_delay_of_the_causal_detector() -> None:
    delays, sd_causal, sd_refined = [], [], []
    for s in range(4):
        rec = _walk("able-bodied", s)
        for side in range(2):
            truth = rec.heel_strike_indices(side)
            det = detect_heel_strikes(rec.hip_deg[:, side])
            lab, _ = refine_heel_strikes(rec.hip_deg[:, side], det, offset_fraction=0.0)
            delays.append(np.mean(det - lab))
            sd_causal.append(timing_error(det, truth)["sd_ms"])
            sd_refined.append(timing_error(lab, truth)["sd_ms"])
    # The maximum is re-located at least the 50 ms confirmation window earlier ...
    assert np.mean(delays) >= 5.0
    # ... and relocating it on the zero-phase signal adds no jitter.
    assert np.mean(sd_refined) <= np.mean(sd_causal)


def test_offset_is_fitted_on_able_bodied_gait_and_lies_in_terminal_swing() -> None:
    pairs = []
    for s in range(3):
        rec = _walk("able-bodied", s)
        pairs += [(rec.hip_deg[:, i], rec.heel_strike_indices(i)) for i in range(2)]
    fit = fit_heel_strike_offset(pairs)
    # The flexion maximum comes a few % of the cycle before heel contact (terminal swing).
    assert 0.02 < fit["offset_fraction"] < 0.15 and fit["n"] > 100
    with pytest.raises(ValueError, match="no detection"):
        fit_heel_strike_offset([(np.zeros(500), np.array([10, 20]))])


def test_shipped_offset_file_loads_and_bad_files_are_refused(tmp_path: Path) -> None:
    shipped = load_heel_strike_offset(REPO_ROOT / "configs" / "models" / "heel_strike_offset.json")
    assert 0.0 < shipped < 0.2
    with pytest.raises(FileNotFoundError, match="write_heel_strike_offset"):
        load_heel_strike_offset(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"offset": 0.1}))
    with pytest.raises(ValueError, match="offset_fraction"):
        load_heel_strike_offset(bad)
    bad.write_text(json.dumps({"offset_fraction": 0.9}))
    with pytest.raises(ValueError, match=r"\(-0.5, 0.5\)"):
        load_heel_strike_offset(bad)


def test_footswitch_has_its_published_bias_and_spread_and_is_deterministic() -> None:
    truth = np.arange(100, 100_000, 120)
    model = FootswitchModel(bias_ms=15.0, jitter_sd_ms=10.0, donning_sd_ms=0.0)
    ev = model.events(truth, 100_100, seed=3)
    err = timing_error(ev, truth)
    assert err["missed"] == 0 and err["false_positives"] == 0
    assert err["mean_ms"] == pytest.approx(15.0, abs=1.0)
    assert err["sd_ms"] == pytest.approx(np.hypot(10.0, 10.0 / np.sqrt(12)), rel=0.15)
    np.testing.assert_array_equal(ev, model.events(truth, 100_100, seed=3))
    assert not np.array_equal(
        FootswitchModel().events(truth, 100_100, 3), FootswitchModel().events(truth, 100_100, 4)
    )


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"jitter_sd_ms": -1.0}, ">= 0"), ({"bias_ms": 500.0}, "200 ms")],
)
def test_footswitch_refuses_bad_settings(kwargs: dict[str, float], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        FootswitchModel(**kwargs)


def test_refine_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="shape"):
        refine_heel_strikes(np.zeros((10, 2)), np.array([1]))
    with pytest.raises(ValueError, match="offset_fraction"):
        refine_heel_strikes(np.zeros(100), np.array([1]), offset_fraction=0.7)
    with pytest.raises(ValueError, match="index into"):
        refine_heel_strikes(np.zeros(100), np.array([150]))


def test_evaluation_sources_give_labels_and_their_timing() -> None:
    from controller.research.evaluation import heel_strike_labels, pool_timing

    recs = [_walk("hemiplegic", 2, 0.6)]
    assert heel_strike_labels(recs, "force-plate", (None, None), 0) == (None, None, [])
    trig, lab, timing = heel_strike_labels(recs, "footswitch", (None, None), 0)
    assert trig is not None and lab is not None and len(timing) == 2
    np.testing.assert_array_equal(trig[0][0], lab[0][0])
    pooled = pool_timing(timing)
    assert pooled is not None and 0.0 < pooled["mean_ms"] < 40.0
    trig, lab, timing = heel_strike_labels(recs, "kinematic", (0.076, 0.076), 0)
    assert trig is not None and lab is not None and np.all(trig[0][1] >= lab[0][1])
    with pytest.raises(FileNotFoundError, match="offset correction"):
        heel_strike_labels(recs, "kinematic", (None, None), 0)
    with pytest.raises(ValueError, match="accepted: force-plate"):
        heel_strike_labels(recs, "gps", (None, None), 0)


def test_per_task_calibration_is_each_tasks_own_and_applied_per_recording() -> None:
    from controller.core.config import REPO_ROOT
    from controller.research.evaluation import calibrate_subject, heel_strike_labels
    from controller.research.protocol import load_protocol

    proto = load_protocol("paper", REPO_ROOT / "configs" / "protocols")
    subject = gait.make_subject("hemiplegic", 4, proto.variability)
    lg = calibrate_subject(subject, proto, 4, "LG slow")
    ra = calibrate_subject(subject, proto, 4, "RA nominal")
    assert lg != ra and all(o is not None and 0.0 < o < 0.4 for o in (*lg, *ra))
    recs = [_walk("hemiplegic", 4, 0.6), _walk("hemiplegic", 4, 0.6)]
    _, same, _ = heel_strike_labels(recs, "kinematic-calibrated", lg, 0)
    _, mixed, _ = heel_strike_labels(recs, "kinematic-calibrated", lg, 0, per_recording=[lg, ra])
    assert same is not None and mixed is not None
    np.testing.assert_array_equal(same[0][0], mixed[0][0])
    assert not np.array_equal(same[1][0], mixed[1][0])
    with pytest.raises(ValueError, match="one offset pair per recording"):
        heel_strike_labels(recs, "kinematic-calibrated", lg, 0, per_recording=[lg])
