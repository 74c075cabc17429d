"""``task_label_replay``: manifold replay's ranking over bins keyed by the true task
instead of the manifold grid, each bin holding only that task's newest two cycles."""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import Sample, register
from controller.adaptation.replay.manifold_replay import ManifoldReplay

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter


@register
class TaskLabelReplay(ManifoldReplay):
    name = "task_label_replay"
    seed_index = 3

    def key(self, ad: SideAdapter, sample: Sample) -> str:
        return sample.task
