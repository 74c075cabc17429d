"""Online adaptation with manifold-aware experience replay (paper, Algorithm 1).

One :class:`SideAdapter` per side. Every third heel strike the loop hands over the
last two gait cycles (with 1 s of history so every sample has a full window). The
adapter

1. backward-labels the phase: linear 0 -> 100 % between consecutive heel strikes;
2. computes the frozen features of every sample once (the blocks never change, so a
   bin's features are cached with it);
3. places the two cycles in the gait manifold (PCA of the resampled cycles + cycle
   duration, averaged over the two cycles) and bins them on a grid: a new key opens a
   bin, a known key is replaced by the newest data; binning starts after
   ``binning_after_updates`` adaptations;
4. evaluates the current head on every bin, keeps those with RMSE in
   (``rmse_low_pct``, ``rmse_high_pct``) and replays the ``replay_k`` worst;
5. trains the head alone (Adam, lr 5e-5) on current ∪ replayed data;
6. rejects an update whose weights are not finite (keeps the last good head).

Methods share this code path and differ only in how replay is chosen: each is a
strategy in :mod:`controller.adaptation.replay` (one module per method, the registry the config,
CLI and evaluation take their choices from): ``no_replay`` (paper's baseline),
``manifold_replay`` (paper's method), ``random_replay`` (reservoir of past samples, K
drawn at random - the usual continual-learning baseline) and ``task_label_replay``
(bins keyed by the true task, each holding only that task's newest two cycles). Two
fair references: ``no_replay_matched`` (no replay, the current cycles repeated to match
replay's Adam steps) and ``oracle_replay`` (an informed replay that knows the task).

The stability-plasticity gate (``gate = true``; the paper names suspending adaptation
as future work, after Johnson et al. 2025, IEEE T-MRB 7:1634, who balance stability and
plasticity from the training loss): an update is skipped when the current two cycles'
phase RMSE against their own labels is below ``gate_floor_pct`` - by default the
paper's ``rmse_low_pct`` (2.5 %), the level below which it already treats a bin as
served and never replays it - and their bin exists and is served (its RMSE is below
the floor too). Adaptation resumes with the first update whose cycles open a new bin
or whose error rises above the floor. A skipped update still stores its cycles (the
buffer stays current) but trains nothing and does not count as an adaptation.

Training steps per update: ``epochs_per_update`` passes over the training set in
minibatches of ``batch_size`` (default one pass of 16, the paper's batch size). This
makes the cost grow with the number of replayed bins, as the paper reports for its
latency, and gives replayed and current data equal weight per sample.

The head is linear, so its forward/backward pass and Adam are written out in NumPy
(checked against ``torch.optim.Adam`` in the tests): a torch step costs ~50 us of
overhead for a 162-parameter layer, more than the arithmetic.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.adaptation.manifold import GaitManifold, cycle_vector, grid_key

# Re-exported: the adapter's callers build samples and read bins and method names here.
from controller.adaptation.replay import METHODS as METHODS
from controller.adaptation.replay import Bin as Bin
from controller.adaptation.replay import Sample as Sample
from controller.adaptation.replay import strategy
from controller.adaptation.replay.oracle_replay import ORACLE_TASK_CAPACITY as ORACLE_TASK_CAPACITY
from controller.adaptation.statistics import Stats, StatsBuffer, theta_of
from controller.core.config import AdaptationConfig
from controller.estimator.phase import cos_sin_from_phase, phase_from_cos_sin, phase_rmse_pct

FloatArray = NDArray[np.float64]

SNAPSHOT_MAGIC = b"HIPEXOAS"
#: 2: compressed, float32 features, statistics bins (SideAdapter.snapshot); 1: before.
SNAPSHOT_VERSION = 2
#: The versions :meth:`SideAdapter.restore` reads: a database made before version 2
#: resumes as it did.
SNAPSHOT_VERSIONS_READ = (1, 2)
_HEADER = struct.Struct("<8sI32sQ")  # magic, version, sha256(payload), payload length


class SnapshotError(ValueError):
    """A snapshot could not be restored: wrong format, version or checksum."""


def _read_snapshot(blob: bytes) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """A snapshot's arrays and meta, after checking header, version and checksum."""
    if len(blob) < _HEADER.size:
        raise SnapshotError("snapshot is too short to hold a header")
    magic, version, digest, length = _HEADER.unpack_from(blob)
    if magic != SNAPSHOT_MAGIC:
        raise SnapshotError("not a hipexo adaptation snapshot (bad magic bytes)")
    if version not in SNAPSHOT_VERSIONS_READ:
        readable = ", ".join(str(v) for v in SNAPSHOT_VERSIONS_READ)
        raise SnapshotError(
            f"snapshot format version {version} is not supported (this build reads "
            f"versions {readable})"
        )
    payload = blob[_HEADER.size :]
    if len(payload) != length or hashlib.sha256(payload).digest() != digest:
        raise SnapshotError("snapshot checksum mismatch: the data is corrupt or truncated")
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays["meta"].tobytes().decode())
    except (ValueError, KeyError, OSError, EOFError) as exc:
        raise SnapshotError(f"snapshot payload unreadable: {exc}") from exc
    if not isinstance(meta, dict):
        raise SnapshotError("snapshot payload unreadable: its meta is not an object")
    return arrays, meta


def check_snapshot(blob: bytes) -> int:
    """Verify a snapshot completely (format, version, checksum, payload); its bin count.

    Raises :class:`SnapshotError` naming what is wrong. Used before a snapshot is
    stored, so a corrupt or foreign one never replaces a subject's good state.
    """
    adapter = SideAdapter.restore(AdaptationConfig(), bytes(blob))
    return len(adapter.bins)


def backward_labels(heel_strikes: NDArray[np.int64], n: int) -> FloatArray:
    """Phase (%) for samples 0..n-1, linear between consecutive heel strikes; NaN outside."""
    out = np.full(n, np.nan)
    for a, b in zip(heel_strikes[:-1], heel_strikes[1:], strict=True):
        out[a:b] = (np.arange(a, b) - a) / (b - a) * 100.0
    return out


def make_sample(
    features: FloatArray,
    hip_deg: FloatArray,
    heel_strikes: NDArray[np.int64],
    side: int,
    manifold: GaitManifold,
    rate_hz: float,
    task: str = "",
) -> Sample:
    """Build a :class:`Sample` from per-sample features and the bounding heel strikes.

    ``features``/``hip_deg`` cover the same samples; ``heel_strikes`` index into them
    (three strikes bound two cycles). Samples without a full window (NaN features)
    are dropped.
    """
    hs = np.asarray(heel_strikes, dtype=np.int64)
    labels = backward_labels(hs, len(hip_deg))
    keep = np.isfinite(labels) & np.all(np.isfinite(features), axis=1)
    vecs = [cycle_vector(hip_deg, a, b, side) for a, b in zip(hs[:-1], hs[1:], strict=True)]
    durations = np.diff(hs) / rate_hz
    latent = manifold.latent(np.mean(vecs, axis=0), np.array([np.mean(durations)]))[0]
    return Sample(
        features=np.asarray(features[keep], dtype=np.float32),
        phase_pct=labels[keep],
        latent=latent,
        task=task,
    )


#: Ridge penalty of :func:`fit_head_lstsq`, relative to the mean diagonal of X'X: small
#: enough to leave a well-posed fit unchanged to ~1e-6, large enough to keep 80 strongly
#: correlated feature channels from blowing the weights up where data is thin.
LSTSQ_RIDGE = 1e-6


def fit_head_lstsq(
    features: NDArray[np.floating[Any]], phase_pct: FloatArray, ridge: float = LSTSQ_RIDGE
) -> tuple[FloatArray, FloatArray]:
    """The linear head (w (2, C), b (2,)) that minimises the squared error of
    (cos, sin) of ``phase_pct`` on ``features`` - what the adaptation's loss minimises,
    solved in closed form over all of the data at once: the best a head adaptation can
    reach on that data. Ridge ``ridge * mean(diag X'X)`` on the weights, not the bias."""
    x = np.asarray(features, dtype=np.float64)
    keep = np.all(np.isfinite(x), axis=1) & np.isfinite(phase_pct)
    x, y = x[keep], cos_sin_from_phase(np.asarray(phase_pct)[keep])
    if len(x) <= x.shape[1]:
        raise ValueError(f"need more than {x.shape[1]} labelled samples, got {len(x)}")
    xa = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    gram = xa.T @ xa
    reg = np.full(xa.shape[1], ridge * float(np.mean(np.diag(gram)[:-1])))
    reg[-1] = 0.0
    theta = np.linalg.solve(gram + np.diag(reg), xa.T @ y)  # (C+1, 2)
    return theta[:-1].T.copy(), theta[-1].copy()


@dataclass
class UpdateResult:
    accepted: bool
    latency_ms: float
    n_update: int
    key: str | None
    bins: int
    replayed: list[str]
    replayed_tasks: list[str]
    train_samples: int
    loss: float
    bin_rmse_pct: dict[str, float] = field(default_factory=dict)
    #: Adam steps this update took (0 when the gate skipped it).
    steps: int = 0
    #: Whether the stability-plasticity gate skipped the training.
    skipped: bool = False
    #: Phase RMSE (%) of the head before the update on the current cycles' labels.
    current_rmse_pct: float = float("nan")


class _EvalSet:
    """Every bin's evaluation points in one preallocated array, and the ranking kept
    incrementally (Algorithm 1's "evaluate error on all bins, rank, top K", bounded).

    The RMSE is computed on ``EVAL_POINTS`` evenly spaced samples of each bin's two
    cycles, stored in float32 slots of one array (all bins in one matmul where all are
    needed). The phase error varies smoothly within a cycle, so this tracks the full-bin
    RMSE closely (tested).

    **Incremental ranking.** Every bin's RMSE changes with the head, so after an update
    no score is exact any more; but the head moves little per update (Adam, lr 5e-5),
    and how far a score can have moved is bounded. For a bin scored under head ``θ₀``
    with points ``x̃ᵢ = [xᵢ, 1]`` and outputs ``yᵢ = θ₀ x̃ᵢ``, under ``θ`` each output
    moves by at most ``D ‖x̃ᵢ‖`` (``D = ‖θ - θ₀‖_F``), so its angle (the phase) by at
    most ``dᵢ = asin(D ‖x̃ᵢ‖ / ‖yᵢ‖)`` (π once that ratio reaches 1), and the RMSE - a
    norm of the per-point errors, each of which moves by at most its phase's move - by
    at most ``sqrt(mean dᵢ²)`` (× 100/2π in %). That bound is tabulated per bin when it
    is scored, on a geometric grid of ``D`` (it grows with ``D``, so the next grid
    value above the actual ``D`` gives a valid bound in O(1)).

    Each scoring also keeps the gradient of the bin's RMSE with respect to the head, so
    its RMSE under a later head has a first-order estimate (one dot product per bin).

    :meth:`select` then scores exactly the bins the update stored (always) and the
    ``refresh`` stalest (round-robin, so displayed RMSEs stay recent), takes the ``2K``
    candidates (those the bounds do not rule out of the band) with the highest
    estimates (``argpartition``: no full sort), scores those exactly, and keeps the K
    best. If the K-th exact score is above every other candidate's upper bound, no bin
    left unscored can outrank it: the selection is exactly Algorithm 1's full ranking
    (``certified``; the property tests compare them). If not, it widens once to the
    ``max_rescore`` highest estimates and checks again.

    **The approximation against Algorithm 1.** When even that is not certified (the
    bounds are worst cases, ~20x the actual change with the real features, so with the
    real model this is the common case beyond a few dozen bins), the update replays the
    K best *exact* scores among the ``max_rescore`` highest first-order estimates, and
    counts itself in ``uncertified``. Measured on 300 updates of hemiplegic walking (166
    bins, the paper's band): the same K bins as the full ranking in every update. An
    update never scores more than ``1 + refresh + max_rescore`` bins whatever the
    buffer's size, and every replayed bin is in the RMSE band under the current head
    (its score is exact).
    """

    EVAL_POINTS = 50
    #: Head distances ‖θ - θ₀‖_F at which each bin's bound is tabulated.
    D_GRID = np.geomspace(1e-4, 1.0, 16)

    def __init__(self, channels: int, capacity: int = 32) -> None:
        self.feats = np.empty((capacity, self.EVAL_POINTS, channels), dtype=np.float32)
        self.phase = np.empty((capacity, self.EVAL_POINTS))
        #: Per slot: last score, the head it was scored under, its bound table (class
        #: doc), each point's ‖x̃ᵢ‖.
        self.score = np.full(capacity, np.nan)
        self.theta = np.full((capacity, 2, channels + 1), np.nan)
        self.bound = np.full((capacity, self.D_GRID.size), 50.0)
        #: d RMSE / d θ at the head it was scored under: the first-order estimate.
        self.grad = np.zeros((capacity, 2, channels + 1))
        self.xnorm = np.empty((capacity, self.EVAL_POINTS))
        self.scored_at = np.zeros(capacity, dtype=np.int64)
        self.slots: dict[str, int] = {}
        self.keys: list[str] = []
        self.rounds = 0
        self.rescored = 0
        self.uncertified = 0
        #: Whether the last selection is provably the full ranking's.
        self.certified = True

    def _grow(self) -> None:
        grow = len(self.feats)
        self.feats = np.concatenate([self.feats, np.empty_like(self.feats[:grow])])
        self.phase = np.concatenate([self.phase, np.empty_like(self.phase[:grow])])
        self.score = np.concatenate([self.score, np.full(grow, np.nan)])
        self.theta = np.concatenate([self.theta, np.full_like(self.theta[:grow], np.nan)])
        self.bound = np.concatenate([self.bound, np.full_like(self.bound[:grow], 50.0)])
        self.grad = np.concatenate([self.grad, np.zeros_like(self.grad[:grow])])
        self.xnorm = np.concatenate([self.xnorm, np.empty_like(self.xnorm[:grow])])
        self.scored_at = np.concatenate([self.scored_at, np.zeros(grow, dtype=np.int64)])

    def put(self, key: str, sample: Sample) -> None:
        slot = self.slots.get(key)
        if slot is None:
            slot = len(self.slots)
            if slot == len(self.feats):
                self._grow()
            self.slots[key] = slot
            self.keys.append(key)
        idx = np.linspace(0, len(sample.phase_pct) - 1, self.EVAL_POINTS).round().astype(int)
        self.feats[slot] = sample.features[idx]
        self.phase[slot] = sample.phase_pct[idx]
        f = self.feats[slot].astype(np.float64)
        self.xnorm[slot] = np.sqrt(np.sum(f * f, axis=1) + 1.0)
        self.theta[slot] = np.nan  # new data: no score holds
        self.score[slot] = np.nan

    def _outputs(self, slots: slice | NDArray[np.int64], w: FloatArray, b: FloatArray) -> Any:
        """Head outputs (m, P, 2) of the slots' points: one 2-d matmul."""
        feats = self.feats[slots]
        m, p, c = feats.shape
        out = feats.reshape(m * p, c) @ w.T.astype(np.float32) + b.astype(np.float32)
        return out.reshape(m, p, 2).astype(np.float64)

    def _rmse_from(self, out: FloatArray, phase: FloatArray) -> FloatArray:
        err = np.mod(phase_from_cos_sin(out) - phase + 50.0, 100.0) - 50.0
        return np.asarray(np.sqrt(np.mean(err**2, axis=1)))

    def rmse(self, w: FloatArray, b: FloatArray) -> dict[str, float]:
        """Every bin's RMSE under head (w, b): Algorithm 1's full evaluation."""
        n = len(self.slots)
        if n == 0:
            return {}
        rmse = self._rmse_from(self._outputs(slice(0, n), w, b), self.phase[:n])
        return {key: float(rmse[slot]) for key, slot in self.slots.items()}

    def rescore(self, slots: NDArray[np.int64], w: FloatArray, b: FloatArray) -> None:
        """Score ``slots`` exactly under (w, b) and tabulate their bounds."""
        if slots.size == 0:
            return
        self.rounds += 1
        self.rescored += int(slots.size)
        out = self._outputs(slots, w, b)
        self.score[slots] = self._rmse_from(out, self.phase[slots])
        self.theta[slots] = np.concatenate([w, b[:, None]], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = self.xnorm[slots] / np.sqrt(np.sum(out * out, axis=2))  # (m, P)
            ratio = q[:, :, None] * self.D_GRID  # (m, P, G)
            d = np.where(ratio < 1.0, np.arcsin(np.minimum(ratio, 1.0)), np.pi)
        self.bound[slots] = np.sqrt(np.mean(d * d, axis=1)) * (50.0 / np.pi)
        # d RMSE/dθ = mean(eᵢ dφᵢ/dyᵢ x̃ᵢᵀ) / RMSE, dφ/dy = (100/2π) (-y₂, y₁) / ‖y‖².
        err = np.mod(phase_from_cos_sin(out) - self.phase[slots] + 50.0, 100.0) - 50.0
        rmse = np.maximum(self.score[slots], 1e-9)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = err * (50.0 / np.pi) / np.sum(out * out, axis=2) / (out.shape[1] * rmse)
        c = np.where(np.isfinite(c), c, 0.0)
        v = np.stack([-out[:, :, 1] * c, out[:, :, 0] * c], axis=2)  # (m, P, 2)
        feats = self.feats[slots].astype(np.float64)
        self.grad[slots, :, :-1] = np.einsum("mpj,mpc->mjc", v, feats)
        self.grad[slots, :, -1] = v.sum(axis=1)
        self.scored_at[slots] = self.rescored

    def deviation(self, w: FloatArray, b: FloatArray) -> FloatArray:
        """Per slot: how far its RMSE (%) can be from its stored score under (w, b)."""
        n = len(self.slots)
        theta = np.concatenate([w, b[:, None]], axis=1)
        dist = np.sqrt(np.sum((self.theta[:n] - theta) ** 2, axis=(1, 2)))
        g = np.searchsorted(self.D_GRID, dist)  # the first grid value >= dist
        inside = g < self.D_GRID.size
        dev = np.full(n, 50.0)
        dev[inside] = self.bound[np.flatnonzero(inside), g[inside]]
        # float32 scoring: exact slots are exact; stale ones get a rounding margin.
        dev = np.where(dist > 0, np.minimum(dev, 50.0) + 1e-3, 0.0)
        return np.asarray(np.where(np.isfinite(dev), dev, 50.0))

    def estimate(self, w: FloatArray, b: FloatArray, slots: NDArray[np.int64]) -> FloatArray:
        """First-order estimate of the slots' RMSE under (w, b) (not a bound)."""
        theta = np.concatenate([w, b[:, None]], axis=1)
        delta = np.nan_to_num(theta - self.theta[slots], nan=0.0)
        est = self.score[slots] + np.einsum("mjc,mjc->m", self.grad[slots], delta)
        return np.asarray(np.where(np.isfinite(est), est, 100.0))

    def select(
        self,
        w: FloatArray,
        b: FloatArray,
        k: int,
        lo: float,
        hi: float,
        exclude: str | None,
        max_rescore: int = 48,
        refresh: int = 4,
    ) -> list[str]:
        """The keys of the ``k`` bins with the highest RMSE in (lo, hi) under (w, b),
        highest first, as a full ranking would choose them (class doc)."""
        n = len(self.slots)
        self.certified = True
        if n == 0 or k == 0:
            return []
        excl = self.slots.get(exclude, -1) if exclude is not None else -1
        fresh = np.flatnonzero(~np.isfinite(self.score[:n]))
        stale = np.argsort(self.scored_at[:n], kind="stable")[:refresh]
        self.rescore(np.union1d(fresh, stale), w, b)
        top = np.empty(0, dtype=np.int64)
        for m in (2 * k, max_rescore):
            dev = self.deviation(w, b)
            r = self.score[:n]
            upper = r + dev
            maybe = (upper > lo) & (r - dev < hi)
            if 0 <= excl < n:
                maybe[excl] = False
            cand = np.flatnonzero(maybe)
            # The m highest upper bounds (no full sort), scored exactly.
            # The m most promising by the first-order estimate (no full sort), then
            # exactly; certification below still uses the rigorous bounds.
            guess = self.estimate(w, b, cand)
            head = cand if cand.size <= m else cand[np.argpartition(-guess, m - 1)[:m]]
            self.rescore(head[dev[head] > 0], w, b)
            r = self.score[:n]
            inside = head[(r[head] > lo) & (r[head] < hi)]
            top = inside[np.lexsort((inside, -r[inside]))[:k]]
            rest = np.setdiff1d(cand, head, assume_unique=True)
            if rest.size == 0:
                return [self.keys[i] for i in top.tolist()]
            # Certified: no bin left unscored can beat the k-th (or fill a free place).
            best_rest = float(np.max(r[rest] + dev[rest]))
            if top.size == k and float(r[top[-1]]) > best_rest:
                return [self.keys[i] for i in top.tolist()]
        self.certified = False
        self.uncertified += 1
        return [self.keys[i] for i in top.tolist()]

    def scores(self) -> dict[str, float]:
        """Each bin's latest score (exact for the bins scored this update)."""
        return {key: float(self.score[slot]) for key, slot in self.slots.items()}


class SideAdapter:
    """Adaptation state of one side: head, optimizer, replay buffer, counters."""

    def __init__(
        self,
        cfg: AdaptationConfig,
        head_w: FloatArray,
        head_b: FloatArray,
        method: str | None = None,
        side: int = 0,
    ) -> None:
        method = method or cfg.method
        self.strategy = strategy(method)
        self.cfg = cfg
        self.method = method
        self.side = side
        self.w = np.array(head_w, dtype=np.float64)
        self.b = np.array(head_b, dtype=np.float64)
        self._m = [np.zeros_like(self.w), np.zeros_like(self.b)]
        self._v = [np.zeros_like(self.w), np.zeros_like(self.b)]
        self._t = 0
        self.n_adapt = 0
        self.rejected = 0
        self.bins: dict[str, Bin] = {}
        self.reservoir: list[Sample] = []
        self.seen = 0
        self.task_seen: dict[str, int] = {}
        self.rng = np.random.default_rng([cfg.seed, side, self.strategy.seed_index])
        self._eval = _EvalSet(self.w.shape[1])
        #: The bins' sufficient statistics (strategies with ``statistics``, e.g.
        #: manifold_ridge), and those of the cycles of the update in progress.
        self.stats = StatsBuffer(self.w.shape[1] + 1) if self.strategy.statistics else None
        self.current_stats: Stats | None = None
        #: Rank bins incrementally (exact within a bounded re-scoring; _EvalSet's doc);
        #: False ranks every bin afresh each update, as Algorithm 1 is written.
        self.incremental = True

    # --- prediction ---------------------------------------------------------------
    def predict_phase(self, features: NDArray[np.floating[Any]]) -> FloatArray:
        return phase_from_cos_sin(np.asarray(features, dtype=np.float64) @ self.w.T + self.b)

    def rmse(self, sample: Sample) -> float:
        return phase_rmse_pct(self.predict_phase(sample.features), sample.phase_pct)

    # --- the update ---------------------------------------------------------------
    def grid_key(self, sample: Sample) -> str:
        """The sample's bin on the manifold grid (``"3,-1,11"``)."""
        k = grid_key(sample.latent, self.cfg.grid_pc, self.cfg.grid_duration_s)
        return f"{k[0]},{k[1]},{k[2]}"

    def _key(self, sample: Sample) -> str:
        return self.strategy.key(self, sample)

    def put_bin(self, key: str, sample: Sample) -> None:
        """Open bin ``key`` with the sample, or give its bin the newest data."""
        if key in self.bins:
            b = self.bins[key]
            b.sample, b.replaced_at = sample, self.n_adapt
        else:
            self.bins[key] = Bin(key, sample, opened_at=self.n_adapt, replaced_at=self.n_adapt)
        self._eval.put(key, sample)

    def put_stats_bin(self, key: str, sample: Sample, stats: Stats, accumulate: bool) -> None:
        """Open bin ``key`` or give it new data, as statistics (the bin's sample keeps
        the newest cycles' latent and task, no features)."""
        assert self.stats is not None
        light = Sample(
            np.empty((0, self.w.shape[1]), dtype=np.float32),
            np.empty(0),
            sample.latent,
            sample.task,
        )
        if key in self.bins:
            b = self.bins[key]
            b.sample, b.replaced_at = light, self.n_adapt
        else:
            self.bins[key] = Bin(key, light, opened_at=self.n_adapt, replaced_at=self.n_adapt)
        self.stats.put(key, stats, accumulate)
        self.bins[key].rmse_pct = self.stats.rmse_pct_of(key, theta_of(self.w, self.b))

    def _store(self, sample: Sample) -> str | None:
        return self.strategy.store(self, sample)

    def score_bins(self) -> None:
        """Every bin's RMSE under the current head (Algorithm 1's full evaluation)."""
        scores = (
            self.stats.rmse_pct(theta_of(self.w, self.b))
            if self.stats is not None
            else self._eval.rmse(self.w, self.b)
        )
        for key, rmse in scores.items():
            self.bins[key].rmse_pct = rmse

    def rank_bins(self, current_key: str | None) -> list[Bin]:
        """The ``replay_k`` bins with the highest RMSE in the band, ranked incrementally
        (:class:`_EvalSet`); bins' RMSEs are their latest scores."""
        # The bin that now holds the current data is already in the training set.
        keys = self._eval.select(
            self.w,
            self.b,
            self.cfg.replay_k,
            self.cfg.rmse_low_pct,
            self.cfg.rmse_high_pct,
            exclude=current_key,
        )
        for key, rmse in self._eval.scores().items():
            self.bins[key].rmse_pct = rmse
        return [self.bins[key] for key in keys]

    def _select_replay(self, current_key: str | None, task: str = "") -> list[Bin]:
        if self.cfg.replay_k == 0:
            return []
        return self.strategy.select(self, current_key, task)

    def rank_all_bins(self, current_key: str | None) -> list[Bin]:
        """Algorithm 1 as written: every bin ranked afresh (the reference of the tests)."""
        candidates = [
            b
            for b in self.bins.values()
            if b.key != current_key and self.cfg.rmse_low_pct < b.rmse_pct < self.cfg.rmse_high_pct
        ]
        candidates.sort(key=lambda b: b.rmse_pct, reverse=True)
        return candidates[: self.cfg.replay_k]

    def _gate_skips(self, sample: Sample, current_rmse: float) -> bool:
        """The stability-plasticity gate: skip when the current cycles are served and
        their bin (looked up before it stores them) is served too (module docstring)."""
        cfg = self.cfg
        if not cfg.gate or self.n_adapt < cfg.binning_after_updates:
            return False
        if not current_rmse < cfg.gate_floor_pct:
            return False
        return self.strategy.gate_served(self, sample)

    def update(self, sample: Sample) -> UpdateResult:
        """One adaptation step on ``sample`` (two cycles); returns what it did."""
        t0 = time.perf_counter()
        current_rmse = self.rmse(sample)
        if self._gate_skips(sample, current_rmse):
            key = self._store(sample)
            if key is not None and key in self.bins:
                self.bins[key].rmse_pct = current_rmse
            return UpdateResult(
                accepted=True,
                latency_ms=(time.perf_counter() - t0) * 1e3,
                n_update=self.n_adapt,
                key=key,
                bins=self.strategy.buffered(self),
                replayed=[],
                replayed_tasks=[],
                train_samples=0,
                loss=float("nan"),
                skipped=True,
                current_rmse_pct=current_rmse,
            )
        key = self._store(sample)
        replay = self._select_replay(key, sample.task)
        for b in replay:
            b.replays += 1
        saved = (
            self.w.copy(),
            self.b.copy(),
            [m.copy() for m in self._m],
            [v.copy() for v in self._v],
            self._t,
        )
        t_before = self._t
        # Overflow here is caught by the finiteness check below, not by warnings.
        with np.errstate(all="ignore"):
            loss, train_samples = self.strategy.fit(self, sample, key, replay)
        steps = self._t - t_before
        accepted = bool(np.all(np.isfinite(self.w)) and np.all(np.isfinite(self.b)))
        if not accepted:
            self.w, self.b, self._m, self._v, self._t = saved
            self.rejected += 1
        self.n_adapt += 1
        return UpdateResult(
            accepted=accepted,
            latency_ms=(time.perf_counter() - t0) * 1e3,
            n_update=self.n_adapt,
            key=key,
            bins=self.strategy.buffered(self),
            replayed=[b.key for b in replay],
            replayed_tasks=[b.sample.task for b in replay],
            train_samples=train_samples,
            loss=loss,
            bin_rmse_pct={b.key: b.rmse_pct for b in self.bins.values()},
            steps=steps,
            current_rmse_pct=current_rmse,
        )

    def train_adam(self, sample: Sample, replay: list[Bin], copies: int) -> tuple[float, int]:
        """The paper's training: Adam over ``copies`` of the current cycles and the
        replayed bins' samples; (last batch's loss, training samples)."""
        # no_replay_matched: the current data repeated, one copy per replay slot;
        # oracle_replay: copies fill the slots no other task's sample could take.
        feats = np.concatenate([sample.features] * copies + [b.sample.features for b in replay])
        targets = np.concatenate([sample.targets] * copies + [b.sample.targets for b in replay])
        return self._train(np.asarray(feats, dtype=np.float64), targets), len(feats)

    def _train(self, feats: FloatArray, targets: FloatArray) -> float:
        """Adam on the head, minibatches of ``batch_size``; returns the last batch's loss.

        Weight and bias are packed into one (2, C+1) array against features with a
        constant 1 column, so each step is one matmul pair and one Adam update
        (element-wise, so identical to updating them separately).
        """
        cfg = self.cfg
        n, c = feats.shape
        x = np.empty((n, c + 1))
        x[:, :c] = feats
        x[:, c] = 1.0
        theta = np.concatenate([self.w, self.b[:, None]], axis=1)
        m = np.concatenate([self._m[0], self._m[1][:, None]], axis=1)
        v = np.concatenate([self._v[0], self._v[1][:, None]], axis=1)
        bs = cfg.batch_size
        beta1, beta2, eps, lr = 0.9, 0.999, 1e-8, cfg.learning_rate
        err = np.zeros((0, 2))
        for _ in range(cfg.epochs_per_update):
            order = self.rng.permutation(n)
            for start in range(0, n, bs):
                idx = order[start : start + bs]
                f = x[idx]
                err = f @ theta.T - targets[idx]
                g = (2.0 / err.size) * (err.T @ f)
                self._t += 1
                m = beta1 * m + (1.0 - beta1) * g
                v = beta2 * v + (1.0 - beta2) * (g * g)
                theta -= (
                    lr * (m / (1.0 - beta1**self._t)) / (np.sqrt(v / (1.0 - beta2**self._t)) + eps)
                )
        self.w, self.b = theta[:, :c].copy(), theta[:, c].copy()
        self._m = [m[:, :c].copy(), m[:, c].copy()]
        self._v = [v[:, :c].copy(), v[:, c].copy()]
        return float(np.mean(err**2)) if err.size else float("nan")

    # --- snapshot / restore ---------------------------------------------------------
    def snapshot(self) -> bytes:
        """The whole state as bytes: format version, SHA-256 checksum, compressed npz.

        Version 2: ``np.savez_compressed``; a bin holds its features in float32 (as the
        adapter holds them) or, for a statistics strategy, no features at all - the
        statistics buffer (:class:`StatsBuffer`, float32 per bin) is stored once.
        Version 1 (uncompressed, raw features only) is still read by :meth:`restore`.
        """
        arrays: dict[str, NDArray[Any]] = {
            "w": self.w,
            "b": self.b,
            "m_w": self._m[0],
            "m_b": self._m[1],
            "v_w": self._v[0],
            "v_b": self._v[1],
        }
        bins_meta = []
        for i, b in enumerate(self.bins.values()):
            if b.sample.features.size:
                arrays[f"bin{i}_f"] = np.asarray(b.sample.features, dtype=np.float32)
                arrays[f"bin{i}_p"] = b.sample.phase_pct
            arrays[f"bin{i}_z"] = b.sample.latent
            bins_meta.append(
                {
                    "key": b.key,
                    "task": b.sample.task,
                    "opened_at": b.opened_at,
                    "replaced_at": b.replaced_at,
                    "replays": b.replays,
                }
            )
        if self.stats is not None:
            if list(self.stats.slots) != list(self.bins):
                raise SnapshotError("statistics and bins disagree: nothing was written")
            arrays.update(self.stats.state())
        for i, s in enumerate(self.reservoir):
            arrays[f"res{i}_f"] = np.asarray(s.features, dtype=np.float32)
            arrays[f"res{i}_p"] = s.phase_pct
            arrays[f"res{i}_z"] = s.latent
        meta = {
            "method": self.method,
            "side": self.side,
            "t": self._t,
            "n_adapt": self.n_adapt,
            "rejected": self.rejected,
            "seen": self.seen,
            "task_seen": self.task_seen,
            "bins": bins_meta,
            "reservoir_tasks": [s.task for s in self.reservoir],
            "rng": self.rng.bit_generator.state,
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        payload = buf.getvalue()
        digest = hashlib.sha256(payload).digest()
        return _HEADER.pack(SNAPSHOT_MAGIC, SNAPSHOT_VERSION, digest, len(payload)) + payload

    @classmethod
    def restore(cls, cfg: AdaptationConfig, blob: bytes) -> SideAdapter:
        """Rebuild an adapter from :meth:`snapshot` bytes (this version or an older one
        in :data:`SNAPSHOT_VERSIONS_READ`); refuses anything corrupt."""
        arrays, meta = _read_snapshot(blob)
        try:
            return cls._from_arrays(cfg, arrays, meta)
        except (ValueError, KeyError, TypeError) as exc:
            raise SnapshotError(f"snapshot payload unreadable: {exc}") from exc

    @classmethod
    def _from_arrays(
        cls, cfg: AdaptationConfig, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]
    ) -> SideAdapter:
        ad = cls(cfg, arrays["w"], arrays["b"], method=meta["method"], side=meta["side"])
        ad._m = [arrays["m_w"].copy(), arrays["m_b"].copy()]
        ad._v = [arrays["v_w"].copy(), arrays["v_b"].copy()]
        ad._t, ad.n_adapt, ad.rejected, ad.seen = (
            meta["t"],
            meta["n_adapt"],
            meta["rejected"],
            meta["seen"],
        )
        ad.task_seen = {str(k): int(v) for k, v in meta.get("task_seen", {}).items()}
        channels = ad.w.shape[1]
        for i, bm in enumerate(meta["bins"]):
            if f"bin{i}_f" in arrays:
                s = Sample(
                    arrays[f"bin{i}_f"], arrays[f"bin{i}_p"], arrays[f"bin{i}_z"], bm["task"]
                )
                ad._eval.put(bm["key"], s)
            else:
                empty = np.empty((0, channels), dtype=np.float32)
                s = Sample(empty, np.empty(0), arrays[f"bin{i}_z"], bm["task"])
            ad.bins[bm["key"]] = Bin(
                bm["key"], s, bm["opened_at"], bm["replaced_at"], replays=bm["replays"]
            )
        if ad.stats is not None:
            ad.stats = StatsBuffer.from_state(arrays, list(ad.bins))
            ad.score_bins()
        for i, task in enumerate(meta["reservoir_tasks"]):
            ad.reservoir.append(
                Sample(arrays[f"res{i}_f"], arrays[f"res{i}_p"], arrays[f"res{i}_z"], task)
            )
        ad.rng.bit_generator.state = meta["rng"]
        return ad

    def bin_table(self) -> list[dict[str, Any]]:
        """Bins for display and recording: key, latent, current RMSE, task (post hoc)."""
        by_stats = self.stats.rmse_pct(theta_of(self.w, self.b)) if self.stats is not None else {}
        return [
            {
                "key": b.key,
                "latent": [float(v) for v in b.sample.latent],
                "rmse_pct": by_stats[b.key] if b.key in by_stats else float(self.rmse(b.sample)),
                "task": b.sample.task,
                "replays": b.replays,
            }
            for b in self.bins.values()
        ]
