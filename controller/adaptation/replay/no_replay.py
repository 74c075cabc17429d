"""``no_replay``: the paper's baseline. Nothing is stored, nothing replayed: each update
trains on the current two cycles alone."""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import ReplayStrategy, Sample, register

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class NoReplay(ReplayStrategy):
    name = "no_replay"
    seed_index = 0

    def store(self, ad: SideAdapter, sample: Sample) -> str | None:
        return None

    def gate_served(self, ad: SideAdapter, sample: Sample) -> bool:
        return True  # no bins to consult: the current cycles' error decides alone
