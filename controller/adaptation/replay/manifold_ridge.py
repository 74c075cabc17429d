"""``manifold_ridge``: the paper's gait-manifold bins, with a closed-form head update.

The head is linear, so a bin can keep the sufficient statistics of its squared error
(X̃ᵀX̃, X̃ᵀY, YᵀY, count; :mod:`controller.adaptation.statistics`) in place of its raw
features, and an update can minimise, in one solve, the squared error over *every* bin
(each at weight 1: one update's worth of data, however long its history) plus a proximal
term ``λ‖θ − θ_current‖²`` that plays the part of the paper's small learning rate: the
head moves only as far as the data asks. ``λ = ridge_alpha × mean diag(X̃ᵀX̃)`` of the
solve's data, so the pull is a fixed fraction of the data's weight at any buffer size;
``ridge_alpha`` is set by a rule fitted on able-bodied data only
(:func:`controller.research.training.fit_ridge_alpha`). A bin's RMSE comes from its
statistics (one dot product), for the gate, the display and the recording.

The current cycles go into their manifold bin as manifold replay's do (binning from
``binning_after_updates`` on; before that they are the solve's only data). With
``ridge_history = "newest"`` a bin holds only its newest two cycles (the paper's
binning); with ``"all"`` it accumulates every two cycles that fell in it (its average).

It consumes no random draws (no minibatches): ``seed_index`` 6 is reserved, and every
other method's generator (seeded by its own index) is untouched by its presence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import Bin, ReplayStrategy, Sample, register

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class ManifoldRidge(ReplayStrategy):
    name = "manifold_ridge"
    seed_index = 6
    statistics = True

    def store(self, ad: SideAdapter, sample: Sample) -> str | None:
        from controller.adaptation.statistics import Stats

        stats = Stats.of(sample.features, sample.targets)
        ad.current_stats = stats
        if ad.n_adapt < ad.cfg.binning_after_updates:
            return None
        key = self.key(ad, sample)
        ad.put_stats_bin(key, sample, stats, accumulate=ad.cfg.ridge_history == "all")
        return key

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        return []  # every bin takes part in the solve through its statistics

    def fit(
        self, ad: SideAdapter, sample: Sample, key: str | None, replay: list[Bin]
    ) -> tuple[float, int]:
        import numpy as np

        from controller.adaptation.statistics import proximal_solve, sq_error, theta_of

        buf = ad.stats
        assert buf is not None and ad.current_stats is not None
        a, b, c, n = buf.sum_a.copy(), buf.sum_b.copy(), buf.sum_c, buf.sum_n
        if key is None:  # not binned yet: the current cycles are not in the sums
            cur = ad.current_stats
            a += cur.a
            b += cur.b
            c += cur.c
            n += cur.n
        try:
            theta, _ = proximal_solve(a, b, theta_of(ad.w, ad.b), ad.cfg.ridge_alpha)
        except np.linalg.LinAlgError:
            theta = np.full_like(b, np.nan)  # rejected by the adapter's finiteness check
        ad.w, ad.b = theta[:-1].T.copy(), theta[-1].copy()
        if np.all(np.isfinite(theta)):
            for k, r in buf.rmse_pct(theta).items():
                ad.bins[k].rmse_pct = r
        # Mean squared error per output, as the Adam methods report their loss.
        loss = (
            sq_error(a, b, c, theta) / max(2.0 * n, 1.0)
            if np.all(np.isfinite(theta))
            else float("nan")
        )
        return loss, int(round(n))
