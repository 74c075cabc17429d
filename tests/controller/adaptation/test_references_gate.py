"""The references (the least-squares bound, equal steps) and the stability-plasticity gate."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller.adaptation.adapter import Sample, SideAdapter, fit_head_lstsq
from controller.core.config import AdaptationConfig
from controller.estimator.phase import cos_sin_from_phase

C = 8


def _head(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.3, (2, C)), rng.normal(0, 0.1, 2)


def _sample(
    ad: SideAdapter, error_pct: float, latent: tuple[float, ...], task: str, seed: int
) -> Sample:
    """Two cycles' worth of features whose current-head phase is ``error_pct`` off."""
    rng = np.random.default_rng(seed)
    feats = rng.normal(0, 1, (200, C)).astype(np.float32)
    predicted = ad.predict_phase(feats)
    return Sample(feats, np.mod(predicted - error_pct, 100.0), np.asarray(latent, float), task)


def test_head_lstsq_bound_is_the_direct_least_squares_solution() -> None:
    rng = np.random.default_rng(3)
    feats = rng.normal(0, 1, (500, C))
    phase = rng.uniform(0, 100, 500)
    phase[::50] = np.nan  # unlabelled samples are left out, as outside the heel strikes
    w, b = fit_head_lstsq(feats, phase, ridge=0.0)
    keep = np.isfinite(phase)
    xa = np.concatenate([feats[keep], np.ones((keep.sum(), 1))], axis=1)
    theta, *_ = np.linalg.lstsq(xa, cos_sin_from_phase(phase[keep]), rcond=None)
    np.testing.assert_allclose(w, theta[:-1].T, atol=1e-10)
    np.testing.assert_allclose(b, theta[-1], atol=1e-10)
    # The default ridge leaves a well-posed fit as it is.
    w_r, b_r = fit_head_lstsq(feats, phase)
    np.testing.assert_allclose(w_r, w, atol=1e-5)
    np.testing.assert_allclose(b_r, b, atol=1e-5)
    with pytest.raises(ValueError, match="labelled samples"):
        fit_head_lstsq(feats[:5], phase[:5])


def test_no_adapted_head_beats_the_bound_on_the_data_it_was_fitted_on() -> None:
    rng = np.random.default_rng(4)
    feats = rng.normal(0, 1, (2000, C))
    true_w = rng.normal(0, 1, (2, C))
    xy = feats @ true_w.T + rng.normal(0, 0.3, (2000, 2))
    phase = np.mod(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])) / 3.6, 100.0)
    w, b = fit_head_lstsq(feats, phase)
    target = cos_sin_from_phase(phase)
    bound = np.mean((feats @ w.T + b - target) ** 2)
    ad = SideAdapter(replace(AdaptationConfig(), learning_rate=1e-2), *_head(), "no_replay")
    for _ in range(30):
        ad._train(feats, target)
    assert bound <= np.mean((feats @ ad.w.T + ad.b - target) ** 2)


def test_oracle_and_matched_take_equal_adam_steps_per_update() -> None:
    """With fewer than K other tasks to replay, the oracle fills its slots, so every
    update trains on 1 + K two-cycle samples, like no_replay_matched."""
    cfg = AdaptationConfig()
    steps: dict[str, list[int]] = {}
    for method in ("no_replay_matched", "oracle_replay"):
        ad = SideAdapter(cfg, *_head(), method)
        got = []
        for i in range(24):
            task = ("LG", "RA", "RD")[i // 8]
            latent = (10.0 * (i // 8), 0.0, 1.1)
            got.append(ad.update(_sample(ad, 8.0, latent, task, seed=i)).steps)
        steps[method] = got
    assert steps["oracle_replay"] == steps["no_replay_matched"]
    assert all(s == -(-200 * (1 + cfg.replay_k) // cfg.batch_size) for s in steps["oracle_replay"])
    # Manifold replay counts its own, fewer while its buffer has fewer than K bins.
    ad = SideAdapter(cfg, *_head(), "manifold_replay")
    first = ad.update(_sample(ad, 8.0, (0.0, 0.0, 1.1), "LG", seed=0)).steps
    assert first == -(-200 // cfg.batch_size)


def test_gate_skips_on_a_converged_stream_and_resumes_on_a_new_task() -> None:
    cfg = replace(AdaptationConfig(), gate=True)
    ad = SideAdapter(cfg, *_head(), "manifold_replay")
    results = [ad.update(_sample(ad, 0.5, (0.0, 0.0, 1.1), "LG", seed=i)) for i in range(12)]
    skipped = [r.skipped for r in results]
    # Before binning starts (4 updates) and on the update that opens the bin: trained.
    assert skipped[:5] == [False] * 5
    # Afterwards the cycles are served (0.5 % < 2.5 %) and so is their bin: skipped.
    assert all(skipped[5:])
    assert all(r.steps == 0 for r in results[5:]) and ad.n_adapt == 5
    w_before = ad.w.copy()
    # A new task: its error is high -> adaptation resumes at once.
    r = ad.update(_sample(ad, 12.0, (40.0, 0.0, 1.4), "RA", seed=100))
    assert not r.skipped and r.steps > 0 and not np.array_equal(ad.w, w_before)
    # Error rising on the known task resumes too.
    r = ad.update(_sample(ad, 6.0, (0.0, 0.0, 1.1), "LG", seed=101))
    assert not r.skipped
    # A well-served sample that opens a new bin is trained on, not skipped.
    r = ad.update(_sample(ad, 0.5, (80.0, 0.0, 1.1), "RD", seed=102))
    assert not r.skipped


def test_gate_off_never_skips() -> None:
    ad = SideAdapter(AdaptationConfig(), *_head(), "manifold_replay")
    results = [ad.update(_sample(ad, 0.5, (0.0, 0.0, 1.1), "LG", seed=i)) for i in range(8)]
    assert not any(r.skipped for r in results) and ad.n_adapt == 8


def test_retention_mode_streams_a_trial_with_the_head_frozen() -> None:
    """stream_side(adapt=False), the retention test's path: no update, the head as it
    was, every estimate from it; the same call adapting does update."""
    from controller.core.config import load_config
    from controller.estimator.tcn import head_numpy, stream_features
    from controller.research.evaluation import Baseline, stream_side
    from controller.sim import gait

    cfg = load_config(None)
    base = Baseline.load(cfg.resolve(cfg.paths.models_dir))
    rec = gait.simulate(gait.make_subject("hemiplegic", 2), [gait.Segment("LG", 0.6, 20.0)], 0)
    feats = stream_features(base.models[0], rec.hip_deg, 0)
    for adapt in (False, True):
        ad = SideAdapter(cfg.adaptation, *head_numpy(base.models[0]), "manifold_replay")
        w0 = ad.w.copy()
        est = stream_side(
            ad, feats, rec, 0, base.manifold, 0, cfg, "LG slow", base.models[0].rf, adapt=adapt
        )
        if adapt:
            assert ad.n_adapt > 0 and not np.array_equal(ad.w, w0)
        else:
            assert ad.n_adapt == 0 and np.array_equal(ad.w, w0)
            np.testing.assert_array_equal(est, ad.predict_phase(feats))
