"""Algorithm 1: labelling, binning, replay selection, the head update, snapshots."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from controller.adaptation.adapter import (
    Sample,
    SideAdapter,
    SnapshotError,
    backward_labels,
)
from controller.adaptation.manifold import GaitManifold
from controller.core.config import AdaptationConfig, load_config
from controller.estimator.tcn import cos_sin_from_phase
from controller.research.evaluation import stream_side
from controller.sim import gait

C = 8


def _head(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.3, (2, C)), rng.normal(0, 0.1, 2)


def _sample_with_error(
    ad: SideAdapter, error_pct: float, latent: tuple[float, ...], task: str = "", seed: int = 0
) -> Sample:
    """Features whose current-head phase is off from the labels by ``error_pct``."""
    rng = np.random.default_rng(seed)
    feats = rng.normal(0, 1, (200, C)).astype(np.float32)
    predicted = ad.predict_phase(feats)
    return Sample(feats, np.mod(predicted - error_pct, 100.0), np.asarray(latent, float), task)


def test_backward_labels_are_linear_between_heel_strikes() -> None:
    labels = backward_labels(np.array([10, 20, 40]), 50)
    assert np.all(np.isnan(labels[:10])) and np.all(np.isnan(labels[40:]))
    np.testing.assert_allclose(labels[10:20], np.arange(10) * 10.0)
    np.testing.assert_allclose(labels[20:40], np.arange(20) * 5.0)


def test_numpy_head_update_matches_torch_adam() -> None:
    cfg = replace(AdaptationConfig(), batch_size=10_000, epochs_per_update=7, learning_rate=1e-2)
    w, b = _head()
    rng = np.random.default_rng(1)
    feats = rng.normal(0, 1, (300, C))
    targets = cos_sin_from_phase(rng.uniform(0, 100, 300))
    ad = SideAdapter(cfg, w, b, "no_replay")
    ad._train(feats, targets)
    lin = torch.nn.Linear(C, 2).double()
    with torch.no_grad():
        lin.weight.copy_(torch.as_tensor(w))
        lin.bias.copy_(torch.as_tensor(b))
    opt = torch.optim.Adam(lin.parameters(), lr=1e-2)
    x, y = torch.as_tensor(feats), torch.as_tensor(targets)
    for _ in range(7):
        opt.zero_grad()
        torch.nn.functional.mse_loss(lin(x), y).backward()
        opt.step()
    np.testing.assert_allclose(ad.w, lin.weight.detach().numpy(), atol=1e-10)
    np.testing.assert_allclose(ad.b, lin.bias.detach().numpy(), atol=1e-10)


def test_binning_starts_after_four_updates_and_known_keys_are_replaced() -> None:
    cfg = replace(AdaptationConfig(), grid_pc=10.0, grid_duration_s=0.1)
    ad = SideAdapter(cfg, *_head(), "manifold_replay")
    for i in range(4):
        ad.update(_sample_with_error(ad, 5.0, (1.0, 1.0, 1.05), seed=i))
        assert ad.bins == {}
    r = ad.update(_sample_with_error(ad, 5.0, (1.0, 1.0, 1.05), seed=10))
    assert r.key == "0,0,10" and list(ad.bins) == ["0,0,10"]
    newest = _sample_with_error(ad, 5.0, (9.0, 2.0, 1.09), seed=11)  # same grid cell
    ad.update(newest)
    assert len(ad.bins) == 1 and ad.bins["0,0,10"].sample is newest
    ad.update(_sample_with_error(ad, 5.0, (-3.0, 2.0, 1.09), seed=12))  # new PC1 cell
    assert set(ad.bins) == {"0,0,10", "-1,0,10"}


def test_replay_takes_the_k_worst_bins_inside_the_rmse_band() -> None:
    cfg = replace(
        AdaptationConfig(), binning_after_updates=0, replay_k=2, learning_rate=0.0, grid_pc=1.0
    )
    ad = SideAdapter(cfg, *_head(), "manifold_replay")
    for i, err in enumerate((1.0, 6.0, 12.0, 18.0, 30.0)):
        ad.update(_sample_with_error(ad, err, (100.0 * i, 0.0, 1.0), seed=i))
    r = ad.update(_sample_with_error(ad, 3.0, (999.0, 0.0, 1.0), seed=99))
    rmse = {k: round(v) for k, v in r.bin_rmse_pct.items()}
    assert rmse == {
        "0,0,10": 1,
        "100,0,10": 6,
        "200,0,10": 12,
        "300,0,10": 18,
        "400,0,10": 30,
        "999,0,10": 3,
    }
    # 30 % and 1 % lie outside (2.5, 20); the current bin (3 %) is not replayed twice.
    assert r.replayed == ["300,0,10", "200,0,10"]
    assert r.train_samples == 3 * 200


def test_no_replay_keeps_no_bins_and_trains_on_current_data_only() -> None:
    ad = SideAdapter(replace(AdaptationConfig(), binning_after_updates=0), *_head(), "no_replay")
    for i in range(6):
        r = ad.update(_sample_with_error(ad, 8.0, (10.0 * i, 0.0, 1.0), seed=i))
    assert ad.bins == {} and r.replayed == [] and r.train_samples == 200


def test_task_label_replay_keys_bins_by_the_true_task() -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=0)
    ad = SideAdapter(cfg, *_head(), "task_label_replay")
    for i, task in enumerate(("LG slow", "RA slow", "LG slow")):
        ad.update(_sample_with_error(ad, 8.0, (10.0 * i, 0.0, 1.0), task=task, seed=i))
    assert set(ad.bins) == {"LG slow", "RA slow"}


def test_random_replay_keeps_a_bounded_reservoir() -> None:
    cfg = replace(AdaptationConfig(), reservoir_capacity=5, replay_k=3, learning_rate=0.0)
    ad = SideAdapter(cfg, *_head(), "random_replay")
    for i in range(40):
        r = ad.update(_sample_with_error(ad, 8.0, (0.0, 0.0, 1.0), seed=i))
    assert len(ad.reservoir) == 5 and ad.seen == 40 and len(r.replayed) == 3


def test_non_finite_update_is_rejected_and_last_good_head_kept() -> None:
    ad = SideAdapter(AdaptationConfig(), *_head(), "no_replay")
    ad.update(_sample_with_error(ad, 8.0, (0.0, 0.0, 1.0)))
    good_w, good_b = ad.w.copy(), ad.b.copy()
    bad = _sample_with_error(ad, 8.0, (0.0, 0.0, 1.0), seed=3)
    bad.features[5, 2] = np.inf
    r = ad.update(bad)
    assert not r.accepted and ad.rejected == 1
    np.testing.assert_array_equal(ad.w, good_w)
    np.testing.assert_array_equal(ad.b, good_b)


@pytest.mark.parametrize("method", ["manifold_replay", "random_replay", "task_label_replay"])
def test_snapshot_restores_identical_predictions_and_next_update(method: str) -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=1, grid_pc=50.0)
    ad = SideAdapter(cfg, *_head(), method, side=1)
    for i in range(8):
        ad.update(_sample_with_error(ad, 4.0 + i, (30.0 * i, 0.0, 1.0), task=f"t{i % 3}", seed=i))
    blob = ad.snapshot()
    twin = SideAdapter.restore(cfg, blob)
    probe = np.random.default_rng(5).normal(0, 1, (50, C))
    np.testing.assert_array_equal(twin.predict_phase(probe), ad.predict_phase(probe))
    nxt = _sample_with_error(ad, 9.0, (15.0, 1.0, 1.2), task="t1", seed=77)
    ra, rb = ad.update(nxt), twin.update(nxt)
    assert ra.replayed == rb.replayed and ra.bins == rb.bins
    np.testing.assert_array_equal(ad.w, twin.w)
    np.testing.assert_array_equal(ad.b, twin.b)
    assert twin.side == 1 and twin.n_adapt == ad.n_adapt


def test_corrupt_or_foreign_snapshots_are_refused() -> None:
    ad = SideAdapter(AdaptationConfig(), *_head(), "manifold_replay")
    blob = bytearray(ad.snapshot())
    cfg = AdaptationConfig()
    flipped = bytearray(blob)
    flipped[-20] ^= 0xFF
    with pytest.raises(SnapshotError, match="checksum"):
        SideAdapter.restore(cfg, bytes(flipped))
    with pytest.raises(SnapshotError, match="magic"):
        SideAdapter.restore(cfg, b"NOTASNAP" + bytes(blob[8:]))
    wrong_version = bytearray(blob)
    wrong_version[8] = 99
    with pytest.raises(SnapshotError, match="version 99"):
        SideAdapter.restore(cfg, bytes(wrong_version))
    with pytest.raises(SnapshotError, match="too short"):
        SideAdapter.restore(cfg, b"abc")
    with pytest.raises(SnapshotError, match="checksum"):
        SideAdapter.restore(cfg, bytes(blob[:-100]))


def test_updates_fire_every_third_heel_strike_after_stabilization() -> None:
    cfg = load_config()
    rec = gait.simulate(gait.make_subject("hemiplegic", 0), [gait.Segment("LG", 0.6, 40)], 0)
    feats = np.random.default_rng(0).normal(0, 1, (len(rec), C))
    feats[:100] = np.nan
    manifold = GaitManifold(np.zeros(100), np.eye(2, 100), np.array([0.5, 0.2]))
    ad = SideAdapter(cfg.adaptation, *_head(), "no_replay")
    fired: list[int] = []
    start = 1000
    est = stream_side(
        ad,
        feats,
        rec,
        0,
        manifold,
        start,
        cfg,
        "LG slow",
        101,
        on_update=lambda i, r: fired.append(i),
    )
    hs = rec.heel_strike_indices(0)
    hs = hs[hs >= start]
    assert fired == [int(h) for h in hs[2::3]]
    assert np.all(np.isnan(est[:100])) and np.all(np.isfinite(est[100:]))


def test_bin_rmse_on_evaluation_points_tracks_the_full_bin_rmse() -> None:
    """The per-update ranking uses 50 points per bin; check it against every sample."""
    from controller.adaptation.adapter import make_sample
    from controller.core.config import REPO_ROOT
    from controller.estimator.tcn import TCN, stream_features

    models = REPO_ROOT / "configs" / "models"
    model = TCN.load(models / "left.pt")
    manifold = GaitManifold.load(models / "manifold.json")
    from controller.estimator.tcn import head_numpy

    cfg = replace(AdaptationConfig(), binning_after_updates=0, grid_pc=1.0, learning_rate=0.0)
    ad = SideAdapter(cfg, *head_numpy(model), "manifold_replay")
    rec = gait.simulate(
        gait.make_subject("hemiplegic", 4), [gait.Segment("RA", 0.8, 40, incline_deg=5)], 0
    )
    feats = stream_features(model, rec.hip_deg, 0)
    hs = rec.heel_strike_indices(0)
    hs = hs[hs >= 101]
    for j in range(2, len(hs), 3):
        a, c = int(hs[j - 2]), int(hs[j])
        ad.update(
            make_sample(
                feats[a : c + 1], rec.hip_deg[a : c + 1], hs[j - 2 : j + 1] - a, 0, manifold, 100.0
            )
        )
    fast = ad._eval.rmse(ad.w, ad.b)
    assert len(fast) >= 5
    for key, b in ad.bins.items():
        assert fast[key] == pytest.approx(ad.rmse(b.sample), abs=0.5)


def test_no_replay_matched_takes_the_adam_steps_of_k_replayed_bins_but_stores_nothing() -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=0, replay_k=4, batch_size=16)
    plain = SideAdapter(cfg, *_head(), "no_replay")
    matched = SideAdapter(cfg, *_head(), "no_replay_matched")
    for ad in (plain, matched):
        r = ad.update(_sample_with_error(ad, 8.0, (0.0, 0.0, 1.0), seed=1))
    # 200 samples: 13 minibatches of 16 alone, 63 for five copies (as for K = 4 bins).
    assert plain._t == 13 and matched._t == int(np.ceil(5 * 200 / 16))
    assert matched.bins == {} and r.replayed == [] and r.train_samples == 5 * 200


def test_oracle_replay_keeps_a_bounded_reservoir_per_task_over_its_whole_history() -> None:
    from controller.adaptation.adapter import ORACLE_TASK_CAPACITY

    cfg = replace(AdaptationConfig(), binning_after_updates=0, learning_rate=0.0)
    ad = SideAdapter(cfg, *_head(), "oracle_replay")
    for i in range(60):
        ad.update(_sample_with_error(ad, 8.0, (0.0, 0.0, 1.0), task="LG slow", seed=i))
    held = [b for b in ad.bins.values() if b.sample.task == "LG slow"]
    assert len(held) == ORACLE_TASK_CAPACITY and ad.task_seen["LG slow"] == 60
    # Reservoir sampling, not "newest only": some kept samples are from the first half.
    assert min(b.replaced_at for b in held) < 30


def test_oracle_replay_replays_the_worst_other_tasks_once_each() -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=0, learning_rate=0.0, replay_k=2)
    ad = SideAdapter(cfg, *_head(), "oracle_replay")
    for i, (task, err) in enumerate((("A", 4.0), ("B", 12.0), ("C", 8.0), ("D", 40.0))):
        ad.update(_sample_with_error(ad, err, (0.0, 0.0, 1.0), task=task, seed=i))
    r = ad.update(_sample_with_error(ad, 12.0, (0.0, 0.0, 1.0), task="B", seed=9))
    # D (40 %) is outside the RMSE band; B is the current task; then C, then A.
    assert r.replayed_tasks == ["C", "A"]
    assert r.train_samples == 3 * 200


def test_oracle_snapshot_keeps_its_task_counts() -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=0)
    ad = SideAdapter(cfg, *_head(), "oracle_replay")
    for i in range(5):
        ad.update(_sample_with_error(ad, 8.0, (0.0, 0.0, 1.0), task="RA slow", seed=i))
    back = SideAdapter.restore(cfg, ad.snapshot())
    assert back.task_seen == {"RA slow": 5} and set(back.bins) == set(ad.bins)
