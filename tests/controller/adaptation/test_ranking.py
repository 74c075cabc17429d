"""Incremental bin ranking selects what Algorithm 1's full ranking selects.

Two adapters, identical but for ``incremental``, get the same stream of updates; every
update must replay the same bins in the same order (and so end with the same head),
while the incremental one re-scores only a few bins per update.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.adaptation.adapter import Bin, Sample, SideAdapter
from controller.core.config import AdaptationConfig

C = 16


def _stream(seed: int, n: int, tasks: int) -> list[Sample]:
    """Two-cycle samples whose features carry the phase (a linear head can learn it),
    with task-dependent distortion, at scattered manifold positions."""
    rng = np.random.default_rng(seed)
    distort = rng.normal(0.0, 0.6, size=(tasks, 2, 2))
    out = []
    for _ in range(n):
        task = int(rng.integers(tasks))
        m = int(rng.integers(180, 260))
        phase = np.concatenate([np.linspace(0, 100, m // 2, endpoint=False)] * 2)[:m]
        ang = phase / 100.0 * 2 * np.pi
        cs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        feats = np.empty((len(phase), C))
        feats[:, :2] = cs @ (np.eye(2) + distort[task])
        feats[:, 2:] = rng.normal(0.0, 0.3, size=(len(phase), C - 2))
        latent = np.array([rng.normal(8 * task, 20), rng.normal(0, 20), rng.uniform(0.8, 1.6)])
        out.append(Sample(feats.astype(np.float32), phase, latent, task=f"t{task}"))
    return out


def _pair(cfg: AdaptationConfig, seed: int) -> tuple[SideAdapter, SideAdapter]:
    rng = np.random.default_rng(seed + 1)
    w = np.zeros((2, C))
    w[:, :2] = np.eye(2) + rng.normal(0, 0.2, size=(2, 2))
    w[:, 2:] = rng.normal(0, 0.05, size=(2, C - 2))
    b = rng.normal(0, 0.05, size=2)
    inc = SideAdapter(cfg, w, b, "manifold_replay")
    full = SideAdapter(cfg, w, b, "manifold_replay")
    full.incremental = False
    return inc, full


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    k=st.integers(1, 6),
    tasks=st.integers(1, 6),
    band=st.sampled_from([(2.5, 20.0), (0.0, 100.0), (5.0, 12.0)]),
    lr=st.sampled_from([5e-5, 5e-4, 5e-3]),
)
def test_incremental_ranking_replays_what_the_full_ranking_replays(
    seed: int, k: int, tasks: int, band: tuple[float, float], lr: float
) -> None:
    """Up to the re-scoring budget (here: every update) the two adapters never part:
    same bins replayed in the same order, the same head at the end."""
    cfg = replace(
        AdaptationConfig(),
        replay_k=k,
        rmse_low_pct=band[0],
        rmse_high_pct=band[1],
        learning_rate=lr,
        binning_after_updates=2,
        seed=seed,
    )
    inc, full = _pair(cfg, seed)
    for sample in _stream(seed, 40, tasks):
        a, b = inc.update(sample), full.update(sample)
        assert inc._eval.certified
        assert a.replayed == b.replayed
    np.testing.assert_array_equal(inc.w, full.w)
    assert set(inc.bins) == set(full.bins)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 200),
    k=st.integers(1, 6),
    steps=st.integers(1, 12),
    step=st.sampled_from([1e-4, 1e-3, 1e-2, 1e-1]),
    band=st.sampled_from([(2.5, 20.0), (0.0, 100.0), (8.0, 30.0)]),
)
def test_a_certified_selection_is_the_full_rankings(
    seed: int, n: int, k: int, steps: int, step: float, band: tuple[float, float]
) -> None:
    """Bins scored under different past heads (as the buffer's history leaves them),
    then one selection under a new head: whenever it is certified, it is exactly the top
    k of a full ranking under that head; it never re-scores more than its budget."""
    rng = np.random.default_rng(seed)
    cfg = replace(AdaptationConfig(), replay_k=k, rmse_low_pct=band[0], rmse_high_pct=band[1])
    ad, _ = _pair(cfg, seed)
    ev = ad._eval
    for i, s in enumerate(_stream(seed, n, 4)):
        ev.put(str(i), s)
    w, b = ad.w.copy(), ad.b.copy()
    ev.rescore(np.arange(n), w, b)
    for _ in range(steps):  # history: each past head scored a random part of the buffer
        w = w + rng.normal(0, step, size=w.shape)
        b = b + rng.normal(0, step, size=b.shape)
        ev.rescore(np.flatnonzero(rng.random(n) < 0.3), w, b)
    w = w + rng.normal(0, step, size=w.shape)
    before = ev.rescored
    exclude = str(int(rng.integers(n)))
    got = ev.select(w, b, k, band[0], band[1], exclude, max_rescore=48, refresh=4)
    assert ev.rescored - before <= n
    scores = ev.rmse(w, b)
    ranked = sorted(
        (key for key, r in scores.items() if key != exclude and band[0] < r < band[1]),
        key=lambda key: -scores[key],
    )
    if ev.certified:
        assert got == ranked[:k]
    else:  # budget reached: the best k of those scored, each exact and in the band
        assert len(got) <= k and all(band[0] < scores[key] < band[1] for key in got)
        assert ev.rescored - before <= 4 + 2 * k + 48


def test_a_large_buffer_is_ranked_by_rescoring_a_bounded_number_of_bins() -> None:
    cfg = replace(AdaptationConfig(), rmse_low_pct=0.0, rmse_high_pct=100.0, seed=3)
    inc, _ = _pair(cfg, 3)
    stream = _stream(3, 330, 6)
    ev = inc._eval
    for i, s in enumerate(stream[:300]):  # a buffer of hundreds of bins, all scored
        inc.bins[str(i)] = Bin(str(i), s, 0, 0)
        ev.put(str(i), s)
    ev.rescore(np.arange(300), inc.w, inc.b)
    inc.n_adapt = 10
    for sample in stream[300:]:
        r0 = inc._eval.rescored
        inc.update(sample)
        # new bin + 4 round-robin + 2K then at most the 48 of the budget
        assert inc._eval.rescored - r0 <= 1 + 4 + 8 + 48
