"""The TCN estimator: shapes, causality, exact streaming, persistence, training path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from controller.core.config import REPO_ROOT, EstimatorConfig, load_config
from controller.estimator import runtime, tcn
from controller.research.training import TrainingPlan, recording_rmse, train_baseline
from controller.sim import gait

MODELS = REPO_ROOT / "configs" / "models"


@pytest.fixture(scope="module")
def small_model() -> tcn.TCN:
    torch.manual_seed(0)
    return tcn.TCN(EstimatorConfig(channels=16)).eval()


def test_receptive_field_is_the_one_second_window(small_model: tcn.TCN) -> None:
    assert small_model.rf == 101
    x = torch.randn(3, 2, 250) * 20
    assert small_model(x).shape == (3, 150, 2)
    assert small_model.features(x).shape == (3, 150, 16)


def test_output_is_causal_and_sees_exactly_the_window(small_model: tcn.TCN) -> None:
    x = torch.randn(1, 2, 300) * 20
    base = small_model(x)[0, -1]
    older = x.clone()
    older[..., : 300 - 101] += 50.0  # change only samples outside the last 101
    torch.testing.assert_close(small_model(older)[0, -1], base)
    inside = x.clone()
    inside[..., 300 - 101] += 5.0  # the oldest sample of the window matters
    assert not torch.allclose(small_model(inside)[0, -1], base)


def test_head_on_features_equals_forward(small_model: tcn.TCN) -> None:
    x = torch.randn(2, 2, 120) * 20
    torch.testing.assert_close(small_model.head(small_model.features(x)), small_model(x))


@pytest.mark.parametrize("cls", [runtime.StreamingEstimator, runtime.WindowEstimator])
def test_per_tick_estimators_match_the_batch_network(small_model: tcn.TCN, cls: type) -> None:
    rng = np.random.default_rng(0)
    hip = np.cumsum(rng.normal(0, 1.0, size=(260, 2)), axis=0) + 10
    batch = tcn.stream_features(small_model, hip, side=1)
    est = cls(small_model)
    for i in range(len(hip)):
        feats = est.push(hip[i, 1], hip[i, 0])
        assert est.ready == (i >= 100)
        if est.ready:
            np.testing.assert_allclose(feats, batch[i], rtol=1e-4, atol=1e-4)
    with torch.no_grad():
        expect = small_model.head(torch.as_tensor(batch[-1], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(est.estimate(feats), expect, atol=1e-4)


def test_save_and_load_round_trip(small_model: tcn.TCN, tmp_path: Path) -> None:
    small_model.save(tmp_path / "m.pt")
    loaded = tcn.TCN.load(tmp_path / "m.pt")
    x = torch.randn(1, 2, 150)
    torch.testing.assert_close(loaded(x), small_model(x))
    assert loaded.cfg == small_model.cfg


def test_circular_error_wraps_at_heel_strike() -> None:
    assert tcn.circular_error_pct(np.array([99.0]), np.array([1.0]))[0] == pytest.approx(-2.0)
    assert tcn.circular_error_pct(np.array([2.0]), np.array([98.0]))[0] == pytest.approx(4.0)
    assert tcn.phase_rmse_pct(np.array([1.0, 99.0]), np.array([99.0, 1.0])) == pytest.approx(2.0)
    phase = np.array([0.0, 25.0, 50.0, 99.0])
    np.testing.assert_allclose(tcn.phase_from_cos_sin(tcn.cos_sin_from_phase(phase)), phase)


def test_quick_training_is_deterministic_and_learns(tmp_path: Path) -> None:
    cfg = load_config()
    plan = TrainingPlan.quick()
    a = train_baseline(cfg, plan=plan, seed=3, out_dir=tmp_path / "a", progress=False)
    b = train_baseline(cfg, plan=plan, seed=3, out_dir=tmp_path / "b", progress=False)
    for key in (
        "able_bodied_phase_rmse_pct",
        "hemiplegic_phase_rmse_pct",
        "pca_explained_variance",
    ):
        assert a[key] == b[key]
    # Untrained output is ~uniformly wrong (RMSE ~29 %); one short epoch already learns.
    assert a["able_bodied_phase_rmse_pct"] < 15.0
    assert {p.name for p in (tmp_path / "a").iterdir()} >= {
        "left.pt",
        "right.pt",
        "left.npz",
        "right.npz",
        "manifold.json",
        "baseline_metrics.json",
    }


@pytest.fixture(scope="module")
def baseline() -> list[tcn.TCN]:
    return [tcn.TCN.load(MODELS / f"{side}.pt") for side in ("left", "right")]


def test_shipped_baseline_tracks_new_able_bodied_people(baseline: list[tcn.TCN]) -> None:
    """Subjects no training or validation run has seen (seeds 5000+)."""
    errs = []
    for s in (5000, 5001):
        subject = gait.make_subject("able-bodied", s)
        for seg in (gait.Segment("LG", 1.0, 30), gait.Segment("RA", 0.6, 30, incline_deg=10)):
            rec = gait.simulate(subject, [seg], seed=s)
            errs += [recording_rmse(baseline[side], rec, side) for side in range(2)]
    assert np.mean(errs) <= 5.0


def test_shipped_baseline_is_off_on_hemiplegic_gait(baseline: list[tcn.TCN]) -> None:
    """Unadapted, the able-bodied model misreads emulated hemiplegia (paper: ~15 %)."""
    errs = []
    for s in (900, 901):
        rec = gait.simulate(gait.make_subject("hemiplegic", s), [gait.Segment("LG", 0.6, 30)], s)
        errs += [recording_rmse(baseline[side], rec, side) for side in range(2)]
    assert 10.0 <= np.mean(errs) <= 20.0


def test_shipped_metrics_file_holds_the_required_fields() -> None:
    metrics = json.loads((MODELS / "baseline_metrics.json").read_text())
    assert metrics["able_bodied_phase_rmse_pct"] <= 5.0
    assert 12.0 <= metrics["hemiplegic_phase_rmse_pct"] <= 18.0
    assert 0.0 < metrics["pca_explained_variance"] <= 1.0
    assert -1.0 <= metrics["able_bodied_silhouette"] <= 1.0
