"""``manifold_replay``: the paper's method (Algorithm 1). The two cycles are placed in
the gait manifold and binned on its grid (a new key opens a bin, a known key's bin takes
the newest data; binning starts after ``binning_after_updates`` adaptations); an update
replays the ``replay_k`` bins with the highest RMSE inside (``rmse_low_pct``,
``rmse_high_pct``), ranked incrementally (:class:`controller.adaptation.adapter._EvalSet`) or,
with ``incremental`` off, every bin afresh as Algorithm 1 is written."""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import Bin, ReplayStrategy, register

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class ManifoldReplay(ReplayStrategy):
    name = "manifold_replay"
    seed_index = 1

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        if not ad.incremental:
            ad.score_bins()
            return ad.rank_all_bins(current_key)
        return ad.rank_bins(current_key)
