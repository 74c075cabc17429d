"""manifold_ridge: the statistics, the proximal solve, the bins' RMSE, the snapshot (v2,
small) and the old (v1) snapshots that must still load, the able-bodied rule."""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import replace

import numpy as np
import pytest

from controller.adaptation.adapter import (
    _HEADER,
    SNAPSHOT_MAGIC,
    Sample,
    SideAdapter,
    fit_head_lstsq,
)
from controller.adaptation.replay import METHODS, REPLAY_METHODS
from controller.adaptation.statistics import PCT_PER_RAD, Stats, StatsBuffer, theta_of
from controller.core.config import AdaptationConfig, ConfigError, config_from_dict
from controller.estimator.phase import cos_sin_from_phase
from controller.research.training import choose_ridge

C = 80  # the real head's channels: the snapshot sizes below are the real ones


def _head(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.05, (2, C)), rng.normal(0, 0.1, 2)


def _sample(seed: int, latent: tuple[float, float, float], n: int = 240) -> Sample:
    """Two cycles of features that a linear head can fit, plus noise."""
    rng = np.random.default_rng(seed)
    phase = np.mod(np.arange(n) * (200.0 / n) + rng.uniform(0, 5), 100.0)
    basis = cos_sin_from_phase(phase)
    mix = rng.normal(0, 1, (2, C))
    feats = (basis @ mix + rng.normal(0, 0.3, (n, C))).astype(np.float32)
    return Sample(feats, phase, np.asarray(latent, dtype=float), task=f"t{seed % 3}")


def _cfg(**kw: object) -> AdaptationConfig:
    return replace(AdaptationConfig(method="manifold_ridge", binning_after_updates=0), **kw)  # type: ignore[arg-type]


LATENTS = [(1.0, 1.0, 1.05), (20.0, 1.0, 1.05), (1.0, 30.0, 1.25), (1.0, 1.0, 1.06)]


def test_the_update_is_the_proximal_least_squares_solve_over_every_bin() -> None:
    """After each update the head is argmin Σ_bins ‖X̃θ − Y‖² + λ‖θ − θ₀‖², solved
    directly from the stacked raw samples (bins hold newest data only here)."""
    cfg = _cfg(ridge_history="newest", ridge_alpha=0.05)
    ad = SideAdapter(cfg, *_head())
    newest: dict[str, Sample] = {}
    for i, z in enumerate(LATENTS):
        s = _sample(i, z)
        theta0 = theta_of(ad.w, ad.b)
        res = ad.update(s)
        assert res.accepted and res.steps == 0 and res.key is not None
        newest[res.key] = s
        x = np.concatenate([b.features for b in newest.values()]).astype(np.float64)
        xa = np.column_stack([x, np.ones(len(x))])
        y = np.concatenate([b.targets for b in newest.values()])
        a = xa.T @ xa
        lam = 0.05 * np.mean(np.diag(a)[:-1])
        want = np.linalg.solve(a + lam * np.eye(C + 1), xa.T @ y + lam * theta0)
        np.testing.assert_allclose(theta_of(ad.w, ad.b), want, rtol=1e-4, atol=1e-5)
    assert len(ad.bins) == 3  # the last latent fell in the first bin and replaced it


def test_it_draws_no_random_numbers() -> None:
    """Its generator never advances, so adding it changes no other method's seeded run."""
    ad = SideAdapter(_cfg(), *_head())
    before = json.dumps(ad.rng.bit_generator.state)
    for i, z in enumerate(LATENTS):
        ad.update(_sample(i, z))
    assert json.dumps(ad.rng.bit_generator.state) == before
    assert REPLAY_METHODS["manifold_ridge"].seed_index == 6
    assert METHODS[:6] == (
        "no_replay",
        "manifold_replay",
        "random_replay",
        "task_label_replay",
        "no_replay_matched",
        "oracle_replay",
    )


def test_a_bins_rmse_comes_from_its_statistics() -> None:
    """The (cos, sin) RMSE from X̃ᵀX̃, X̃ᵀY, YᵀY equals the one from the raw samples, and
    is at least the phase RMSE (it adds the output's radial error)."""
    ad = SideAdapter(_cfg(), *_head())
    for i, z in enumerate(LATENTS[:3]):
        ad.update(_sample(i, z))
    raw = {k: _sample(i, z) for i, (k, z) in enumerate(zip(list(ad.bins), LATENTS, strict=False))}
    theta = theta_of(ad.w, ad.b)
    got = ad.stats.rmse_pct(theta) if ad.stats is not None else {}
    for key, s in raw.items():
        x = np.column_stack([s.features.astype(np.float64), np.ones(len(s.features))])
        chord = np.sqrt(np.mean(np.sum((x @ theta - s.targets) ** 2, axis=1))) * PCT_PER_RAD
        assert got[key] == pytest.approx(chord, rel=1e-4)
        # ‖ŷ − y‖ ≥ |sin e| for a phase error e, whatever the output's norm: the
        # statistics never report a bin as better served than it is.
        assert got[key] >= 0.99 * ad.rmse(s)
        assert ad.bins[key].rmse_pct == pytest.approx(got[key], rel=1e-9)
    table = {b["key"]: b["rmse_pct"] for b in ad.bin_table()}
    assert table == pytest.approx(got)


def test_history_all_averages_a_bins_cycles_and_newest_replaces_them() -> None:
    same = [_sample(i, (1.0, 1.0, 1.05)) for i in range(3)]
    stats = [Stats.of(s.features, s.targets) for s in same]
    for history in ("all", "newest"):
        ad = SideAdapter(_cfg(ridge_history=history), *_head())
        for s in same:
            ad.update(s)
        assert ad.stats is not None and len(ad.stats) == 1
        slot = ad.stats.slots[next(iter(ad.bins))]
        held = ad.stats.full(slot)
        if history == "all":
            assert ad.stats.updates[slot] == 3
            want = sum(st.a for st in stats)
            np.testing.assert_allclose(held, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
            # weight 1/3: the bin counts as one update's data in the sums
            np.testing.assert_allclose(ad.stats.sum_a, held / 3.0, rtol=1e-9)
        else:
            assert ad.stats.updates[slot] == 1
            want = stats[-1].a
            np.testing.assert_allclose(held, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_it_approaches_the_least_squares_bound_on_data_it_has_seen() -> None:
    """Cycling over four regions, the head ends near the one fitted on all the data at
    once (the evaluation's head_lstsq_bound), while the Adam method stays far off."""
    samples = [_sample(i, LATENTS[i % 4]) for i in range(24)]
    x = np.concatenate([s.features for s in samples])
    y = np.concatenate([s.phase_pct for s in samples])
    ridge = SideAdapter(_cfg(), *_head())
    adam = SideAdapter(replace(_cfg(), method="manifold_replay"), *_head())
    for s in samples:
        ridge.update(s)
        adam.update(s)
    everything = Sample(x, y, np.zeros(3))
    bound = SideAdapter(_cfg(), *fit_head_lstsq(x, y)).rmse(everything)
    assert ridge.rmse(everything) < 1.1 * bound
    assert adam.rmse(everything) > 2.0 * bound


def test_a_resumed_ridge_adapter_continues_bit_for_bit() -> None:
    cfg = _cfg()
    a = SideAdapter(cfg, *_head())
    for i, z in enumerate(LATENTS[:3]):
        a.update(_sample(i, z))
    b = SideAdapter.restore(cfg, a.snapshot())
    assert b.method == "manifold_ridge" and list(b.bins) == list(a.bins)
    for i in range(3, 8):
        s = _sample(i, LATENTS[i % 4])
        a.update(s)
        b.update(s)
    np.testing.assert_array_equal(a.w, b.w)
    np.testing.assert_array_equal(a.b, b.b)
    assert {k: v.rmse_pct for k, v in a.bins.items()} == {k: v.rmse_pct for k, v in b.bins.items()}


def _bytes_per_bin(method: str) -> float:
    """Snapshot growth per bin: (snapshot with 12 bins − with 2) / 10."""
    cfg = replace(_cfg(), method=method, grid_pc=1.0)
    sizes = []
    for n in (2, 12):
        ad = SideAdapter(cfg, *_head(), method=method)
        for i in range(n):
            ad.update(_sample(i, (5.0 * i, 0.0, 1.05)))
        assert len(ad.bins) == n
        sizes.append(len(ad.snapshot()))
    return (sizes[1] - sizes[0]) / 10


def test_a_statistics_bin_takes_at_most_15_kb_of_snapshot() -> None:
    per_bin = _bytes_per_bin("manifold_ridge")
    assert per_bin <= 15_000
    # A raw-feature bin (240 samples x 80 float32 features) is several times larger.
    assert _bytes_per_bin("manifold_replay") > 3 * per_bin


def _v1_snapshot(ad: SideAdapter) -> bytes:
    """The format before version 2, as it was written: uncompressed npz, float64
    features (the issue's measured 93 kB per bin)."""
    arrays = {"w": ad.w, "b": ad.b, "m_w": ad._m[0], "m_b": ad._m[1]}
    arrays |= {"v_w": ad._v[0], "v_b": ad._v[1]}
    meta_bins = []
    for i, b in enumerate(ad.bins.values()):
        arrays[f"bin{i}_f"] = b.sample.features.astype(np.float64)
        arrays[f"bin{i}_p"] = b.sample.phase_pct
        arrays[f"bin{i}_z"] = b.sample.latent
        meta_bins.append(
            {"key": b.key, "task": b.sample.task, "opened_at": b.opened_at}
            | {"replaced_at": b.replaced_at, "replays": b.replays}
        )
    meta = {
        "method": ad.method,
        "side": ad.side,
        "t": ad._t,
        "n_adapt": ad.n_adapt,
        "rejected": ad.rejected,
        "seen": ad.seen,
        "bins": meta_bins,
        "reservoir_tasks": [],
        "rng": ad.rng.bit_generator.state,
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).digest()
    return _HEADER.pack(SNAPSHOT_MAGIC, 1, digest, len(payload)) + payload


def test_a_version_1_snapshot_still_restores_and_continues() -> None:
    cfg = replace(AdaptationConfig(), binning_after_updates=0)
    a = SideAdapter(cfg, *_head(), method="manifold_replay")
    for i, z in enumerate(LATENTS[:3]):
        a.update(_sample(i, z))
    old = _v1_snapshot(a)
    b = SideAdapter.restore(cfg, old)
    assert list(b.bins) == list(a.bins) and b.n_adapt == a.n_adapt
    np.testing.assert_array_equal(b.w, a.w)
    s = _sample(9, LATENTS[3])
    ra, rb = a.update(s), b.update(s)
    assert ra.replayed == rb.replayed
    np.testing.assert_allclose(b.w, a.w, atol=1e-9)  # float64 features: same to rounding
    # Its re-snapshot is version 2 and smaller (float32, compressed).
    new = b.snapshot()
    assert _HEADER.unpack_from(new)[1] == 2 and len(new) < len(old)


def test_the_config_names_a_bad_ridge_setting() -> None:
    with pytest.raises(ConfigError, match="ridge_history must be one of newest, all"):
        config_from_dict({"adaptation": {"ridge_history": "some"}})
    with pytest.raises(ConfigError, match="ridge_alpha must be positive"):
        config_from_dict({"adaptation": {"ridge_alpha": 0.0}})
    cfg = config_from_dict({"adaptation": {"method": "manifold_ridge"}})
    assert cfg.adaptation.method == "manifold_ridge"


def test_the_able_bodied_rule_takes_the_most_cautious_alpha_on_a_flat_bottom() -> None:
    scores = {("all", a): 0.2287 + 0.02 * a for a in (1.0, 0.1, 0.01, 0.001, 1e-5)}
    scores |= {("newest", a): v + 0.003 for (_, a), v in scores.items()}
    # all: 1e-5 lowest (0.2287); within 1 %: up to 0.1 (0.2307); 1.0 (0.2487) is not.
    assert choose_ridge(scores) == ("all", 0.1)
    assert choose_ridge(scores, tolerance=0.0) == ("all", 1e-5)


def test_stats_buffer_grows_and_round_trips() -> None:
    buf = StatsBuffer(C + 1, capacity=2)
    for i in range(5):
        s = _sample(i, LATENTS[0])
        buf.put(f"k{i}", Stats.of(s.features, s.targets), accumulate=False)
    again = StatsBuffer.from_state(buf.state(), list(buf.slots))
    theta = theta_of(*_head())
    assert again.rmse_pct(theta) == buf.rmse_pct(theta)
    np.testing.assert_array_equal(again.sum_a, buf.sum_a)


def test_a_replay_trial_runs_the_configured_method() -> None:
    """The clinic's [adaptation] method is what a trial with replay on runs."""
    from pathlib import Path

    from controller.core.config import load_config
    from controller.core.spec import TrialSpec
    from controller.core.tasks import Task
    from controller.runtime.trial import HeadlessTrial

    cfg = load_config()
    assert cfg.adaptation.method == "manifold_ridge"  # the clinic's default (README)
    plan = HeadlessTrial(TrialSpec(Task.LG, 1.0), 10.0).plan(cfg, Path("t.mcap"))
    assert plan.method == "manifold_ridge"
    paper = replace(cfg, adaptation=replace(cfg.adaptation, method="manifold_replay"))
    assert HeadlessTrial(TrialSpec(Task.LG, 1.0), 10.0).plan(paper, Path("t.mcap")).method == (
        "manifold_replay"
    )
    off = HeadlessTrial(TrialSpec(Task.LG, 1.0, replay=False), 10.0).plan(cfg, Path("t.mcap"))
    assert off.method == "no_replay"
