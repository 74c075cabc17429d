"""``random_replay``: the usual continual-learning baseline. A reservoir of past samples
(Vitter's algorithm R: every sample seen so far kept with equal probability
capacity/seen, ``reservoir_capacity``), K of them drawn at random per update."""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import Bin, ReplayStrategy, Sample, register

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class RandomReplay(ReplayStrategy):
    name = "random_replay"
    seed_index = 2

    def store(self, ad: SideAdapter, sample: Sample) -> str | None:
        ad.seen += 1
        cap = ad.cfg.reservoir_capacity
        if len(ad.reservoir) < cap:
            ad.reservoir.append(sample)
        else:
            j = int(ad.rng.integers(0, ad.seen))
            if j < cap:
                ad.reservoir[j] = sample
        return None

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        n = min(ad.cfg.replay_k, len(ad.reservoir))
        idx = ad.rng.choice(len(ad.reservoir), size=n, replace=False)
        return [Bin(f"r{i}", ad.reservoir[i], 0, 0) for i in idx.tolist()]

    def gate_served(self, ad: SideAdapter, sample: Sample) -> bool:
        return True  # no bins to consult: the current cycles' error decides alone

    def buffered(self, ad: SideAdapter) -> int:
        return len(ad.reservoir)
