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
- ``replies``: :class:`Ready` once loaded, :class:`SnapshotReply` to each request.

It blocks on the job queue (woken by data, no polling interval) and looks at the control
queue between jobs. It runs as a thread in tests and as its own OS process in
production; it exits on :class:`Shutdown` or when its parent dies.
"""

from __future__ import annotations

import os
import queue
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from controller.adaptation.adapter import SideAdapter, make_sample
from controller.adaptation.manifold import GaitManifold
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
    parse_bin_key,
)
from controller.estimator.frozen import FrozenTCN, load_frozen_models, stream_features
from controller.runtime.workers import parent_alive

SIDES = ("left", "right")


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
        self.adapters = build_adapters(cfg, self.models, cfg.adaptation.method)

    def reset(self, msg: ResetAdaptation) -> None:
        self.adapters = build_adapters(self.cfg, self.models, msg.method, msg.snapshots)

    def snapshot(self) -> SnapshotReply:
        left, right = (a.snapshot() for a in self.adapters)
        return SnapshotReply(
            (left, right), (len(self.adapters[0].bins), len(self.adapters[1].bins))
        )

    def update(self, job: AdaptationJob) -> HeadUpdate:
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
        res = ad.update(sample)
        latent = tuple(float(v) for v in sample.latent)
        return HeadUpdate(
            side=side,
            w=ad.w.copy(),
            b=ad.b.copy(),
            tick=job.tick,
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
        )


def serve_adaptation(
    cfg: Config,
    control: RecvQueue,
    jobs: RecvQueue,
    results: SendQueue,
    replies: SendQueue,
    parent_pid: int,
) -> None:
    """Serve adaptation until :class:`Shutdown` (or the parent's death)."""
    t0 = time.monotonic()
    service = AdaptationService(cfg)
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
            elif isinstance(cmd, SnapshotRequest):
                replies.put(service.snapshot())
        try:
            job = jobs.get(timeout=0.05)
        except queue.Empty:
            continue
        if isinstance(job, AdaptationJob):
            results.put(service.update(job))
