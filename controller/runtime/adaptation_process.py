"""The adaptation process: Algorithm 1 beside the loop, one :class:`SideAdapter` per side.

Started warm by :class:`controller.runtime.runtime.Runtime` (models loaded once), it serves trial
after trial. Messages (all in :mod:`controller.core.messages`):

- ``control``: :class:`ResetAdaptation` at each trial start (method, and the snapshots a
  resumed visit starts from, or None for the baseline), :class:`SnapshotRequest`,
  :class:`Shutdown`;
- ``jobs``: :class:`AdaptationJob` from the loop (two cycles of both hips with 1 s of
  history, and the bounding heel strikes);
- ``results``: :class:`HeadUpdate` (new head weights for that side, and what the update
  did);
- as a process, ``jobs`` and ``results`` are one
  :class:`~controller.runtime.adaptation_link.AdaptationLink`, straight to the controller
  process (its address at the start and in each :class:`ResetAdaptation`); jobs of a
  trial other than the reset's are skipped;
- ``replies``: :class:`Ready` once loaded, :class:`SnapshotReply` to each request.

It blocks on the job queue (woken by data, no polling interval) and looks at the control
queue between jobs. It runs as a thread in tests and as its own OS process in
production; it exits on :class:`Shutdown` or when its parent dies.

As a process it runs at ``SCHED_FIFO`` ``[control] rt_priority -``
:data:`~controller.runtime.realtime.ADAPTATION_BELOW_LOOP` where the kernel grants it
(else the best nice value): below the loop, which always preempts it, above every normal
process (a CPU hog at normal priority held a woken update off the core for tens of ms),
unpinned. Each
:class:`HeadUpdate` carries its stages (:class:`UpdateStages`): when the job arrived, the
features, the ranking and the solve (or Adam), when the result left.
"""

from __future__ import annotations

import os
import queue
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from controller.adaptation.adapter import SideAdapter, make_sample
from controller.adaptation.manifold import GaitManifold
from controller.adaptation.replay import Bin, ReplayStrategy
from controller.core.config import Config
from controller.core.messages import (
    AdaptationJob,
    BinInfo,
    HeadUpdate,
    Ready,
    RecvQueue,
    ResetAdaptation,
    SendQueue,
    Shutdown,
    SnapshotReply,
    SnapshotRequest,
    UpdateStages,
    parse_bin_key,
)
from controller.estimator.frozen import FrozenTCN, load_frozen_models, stream_features
from controller.runtime import realtime
from controller.runtime.adaptation_link import AdaptationLink
from controller.runtime.workers import parent_alive

SIDES = ("left", "right")


class _TimedStrategy:
    """A replay strategy that times its own ranking (``select``), whatever the method;
    everything else is the strategy's."""

    def __init__(self, inner: ReplayStrategy) -> None:
        self._inner = inner
        self.select_s = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def select(self, ad: SideAdapter, current_key: str | None, task: str) -> list[Bin]:
        t0 = time.perf_counter()
        try:
            return self._inner.select(ad, current_key, task)
        finally:
            self.select_s += time.perf_counter() - t0


def _timed(adapters: list[SideAdapter]) -> list[SideAdapter]:
    for ad in adapters:
        ad.strategy = cast(ReplayStrategy, _TimedStrategy(ad.strategy))
    return adapters


def build_adapters(
    cfg: Config,
    models: list[FrozenTCN],
    method: str,
    snapshots: tuple[bytes, ...] | None = None,
) -> list[SideAdapter]:
    if snapshots:
        return [SideAdapter.restore(cfg.adaptation, blob) for blob in snapshots]
    out = []
    for s, model in enumerate(models):
        w, b = model.head()
        out.append(
            SideAdapter(replace(cfg.adaptation, seed=cfg.adaptation.seed + s), w, b, method, s)
        )
    return out


class AdaptationService:
    """The adapters of one trial and the models they need; one update per job."""

    def __init__(self, cfg: Config, models_dir: Path | None = None) -> None:
        path = models_dir or cfg.resolve(cfg.paths.models_dir)
        self.cfg = cfg
        # The frozen blocks as exported arrays, computed with NumPy: no torch here.
        self.models = load_frozen_models(path, expect=cfg.estimator)
        self.manifold = GaitManifold.load(path / "manifold.json")
        self.adapters = _timed(build_adapters(cfg, self.models, cfg.adaptation.method))
        #: The trial whose jobs are taken (None: any; ResetAdaptation sets it).
        self.trial_id: int | None = None

    def reset(self, msg: ResetAdaptation) -> None:
        self.adapters = _timed(build_adapters(self.cfg, self.models, msg.method, msg.snapshots))
        self.trial_id = msg.trial_id

    def takes(self, job: AdaptationJob) -> bool:
        """Whether ``job`` is of the current trial (an earlier one's is skipped)."""
        return self.trial_id is None or job.trial_id == self.trial_id

    def snapshot(self) -> SnapshotReply:
        left, right = (a.snapshot() for a in self.adapters)
        return SnapshotReply(
            (left, right), (len(self.adapters[0].bins), len(self.adapters[1].bins))
        )

    def update(self, job: AdaptationJob) -> HeadUpdate:
        received = time.monotonic()
        t0 = time.perf_counter()
        side = job.side
        hip = np.asarray(job.hip_deg, dtype=np.float64)
        feats = (
            np.asarray(job.features, dtype=np.float64)
            if job.features is not None
            else stream_features(self.models[side], hip, side)
        )
        sample = make_sample(
            feats,
            hip,
            np.asarray(job.heel_strikes),
            side,
            self.manifold,
            self.cfg.control.rate_hz,
            task=job.task,
        )
        ad = self.adapters[side]
        t_features = time.perf_counter()
        timer = cast(_TimedStrategy, ad.strategy)
        ranked_before = timer.select_s
        res = ad.update(sample)
        t_update = time.perf_counter()
        ranking_s = timer.select_s - ranked_before
        latent = tuple(float(v) for v in sample.latent)
        return HeadUpdate(
            side=side,
            w=ad.w.copy(),
            b=ad.b.copy(),
            tick=job.tick,
            trial_id=job.trial_id,
            t_trigger_s=job.t_trigger_s,
            accepted=res.accepted,
            compute_ms=(time.perf_counter() - t0) * 1e3,
            bins=res.bins,
            key=parse_bin_key(res.key),
            current_latent=(latent[0], latent[1], latent[2]),
            replayed=tuple(res.replayed),
            loss=float(res.loss),
            bin_table=tuple(
                BinInfo(
                    key=parse_bin_key(k) or (0, 0, 0),
                    latent=(
                        float(b.sample.latent[0]),
                        float(b.sample.latent[1]),
                        float(b.sample.latent[2]),
                    ),
                    rmse_pct=float(res.bin_rmse_pct.get(k, float("nan"))),
                )
                for k, b in ad.bins.items()
            ),
            stages=UpdateStages(
                trigger_ms=job.trigger_ms,
                job_link_s=job.t_link_s,
                received_s=received,
                features_ms=(t_features - t0) * 1e3,
                ranking_ms=ranking_s * 1e3,
                solve_ms=(t_update - t_features - ranking_s) * 1e3,
                sent_s=time.monotonic(),
            ),
        )


def _schedule(cfg: Config) -> realtime.Scheduling:
    """Below the loop, above normal work (module doc); never pinned, memory not locked
    (the process is not on the loop's deadline: a page fault costs an update a little)."""
    c = cfg.control
    return realtime.apply_scheduling(
        policy=c.rt_policy,
        priority=realtime.adaptation_priority(c) or 1,
        cpu=None,
        lock_memory=False,
        fallback_nice=c.rt_fallback_nice // 2,
        inherit=True,
    )


def serve_adaptation(
    cfg: Config,
    control: RecvQueue,
    jobs: RecvQueue,
    results: SendQueue,
    replies: SendQueue,
    parent_pid: int,
    *,
    own_process: bool = False,
) -> None:
    """Serve adaptation until :class:`Shutdown` (or the parent's death);
    ``own_process``: this is the adaptation process (its scheduling is set, module doc)."""
    t0 = time.monotonic()
    service = AdaptationService(cfg)
    if own_process:
        _schedule(cfg)
    replies.put(Ready("adaptation", os.getpid(), (time.monotonic() - t0) * 1e3))
    while True:
        if not parent_alive(parent_pid):
            return  # the runtime is gone: nothing to adapt for
        while True:
            try:
                cmd = control.get_nowait()
            except queue.Empty:
                break
            if isinstance(cmd, Shutdown):
                return
            if isinstance(cmd, ResetAdaptation):
                service.reset(cmd)
                if isinstance(jobs, AdaptationLink):
                    jobs.connect(cmd.link)
            elif isinstance(cmd, SnapshotRequest):
                replies.put(service.snapshot())
        try:
            job = jobs.get(timeout=0.05)
        except queue.Empty:
            continue
        if isinstance(job, AdaptationJob) and service.takes(job):
            results.put(service.update(job))
