"""``oracle_replay``: an informed-replay reference that knows the task (not an upper
bound: the head the patient's own data would give is ``head_lstsq_bound`` in the
evaluation, :func:`controller.adaptation.adapter.fit_head_lstsq`).

Each task keeps a reservoir (Vitter's algorithm R) of :data:`ORACLE_TASK_CAPACITY`
two-cycle samples covering its whole history; every update ranks the other tasks by the
current head's mean RMSE on their reservoir and replays, from each of the ``replay_k``
worst, its worst sample (same RMSE window as the bins). Slots left over (fewer than
``replay_k`` other tasks inside the window) take the next-worst in-window samples of
those tasks, then copies of the current data, so its training set always holds
``1 + replay_k`` two-cycle samples: the same Adam steps per update as
``no_replay_matched`` (counted, ``UpdateResult.steps``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from controller.adaptation.replay import Bin, ReplayStrategy, Sample, register

if TYPE_CHECKING:
    from controller.adaptation.adapter import SideAdapter

#: Samples per task in the reservoir. Manifold replay holds ~25-40 bins after the
#: paper's six personalization tasks plus a forgetting trial, i.e. ~5-8 per task; 8 per
#: task gives the oracle at least the label-free method's memory.
ORACLE_TASK_CAPACITY = 8


@register
class OracleReplay(ReplayStrategy):
    name = "oracle_replay"
    seed_index = 5

    def store(self, ad: SideAdapter, sample: Sample) -> str | None:
        """Reservoir per task (algorithm R): every past sample of a task equally likely."""
        if ad.n_adapt < ad.cfg.binning_after_updates:
            return None
        seen = ad.task_seen.get(sample.task, 0) + 1
        ad.task_seen[sample.task] = seen
        held = sum(1 for b in ad.bins.values() if b.sample.task == sample.task)
        if held < ORACLE_TASK_CAPACITY:
            slot = held
        else:
            slot = int(ad.rng.integers(0, seen))
            if slot >= ORACLE_TASK_CAPACITY:
                return None
        key = f"{sample.task}#{slot}"
        ad.put_bin(key, sample)
        return key

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        import numpy as np

        ad.score_bins()
        lo, hi = ad.cfg.rmse_low_pct, ad.cfg.rmse_high_pct
        k = ad.cfg.replay_k
        by_task: dict[str, list[Bin]] = {}
        for b in ad.bins.values():
            if b.sample.task != task:
                by_task.setdefault(b.sample.task, []).append(b)
        scored = [(float(np.mean([b.rmse_pct for b in bs])), bs) for bs in by_task.values()]
        scored = [(r, bs) for r, bs in scored if lo < r < hi]
        scored.sort(key=lambda x: x[0], reverse=True)
        ranked = [
            sorted((b for b in bs if lo < b.rmse_pct < hi), key=lambda b: -b.rmse_pct)
            for _, bs in scored[:k]
        ]
        # Round-robin over the worst tasks: each one's worst sample first, then (for
        # slots still free) their next-worst, so equal steps never favour one task.
        out: list[Bin] = []
        depth = 0
        while len(out) < k and any(depth < len(r) for r in ranked):
            out.extend(r[depth] for r in ranked if depth < len(r))
            depth += 1
        return out[:k]

    def copies(self, ad: SideAdapter, replayed: int) -> int:
        return 1 + max(0, ad.cfg.replay_k - replayed)

    def gate_served(self, ad: SideAdapter, sample: Sample) -> bool:
        held = [b for b in ad.bins.values() if b.sample.task == sample.task]
        return bool(held) and all(b.rmse_pct < ad.cfg.gate_floor_pct for b in held)
