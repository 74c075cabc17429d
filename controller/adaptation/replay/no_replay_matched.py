"""``no_replay_matched``: a fair reference for replay. No replay, but the current two
cycles are repeated ``1 + replay_k`` times in the training set, so an update takes as many
Adam steps as a manifold-replay update whose K bins are all replayed. Without it part of
replay's gain over ``no_replay`` could simply be the five-fold step count."""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import register
from controller.adaptation.replay.no_replay import NoReplay

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class NoReplayMatched(NoReplay):
    name = "no_replay_matched"
    seed_index = 4

    def copies(self, ad: SideAdapter, replayed: int) -> int:
        return 1 + ad.cfg.replay_k
