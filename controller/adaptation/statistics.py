"""Sufficient statistics of the linear head's squared error, per bin, and the proximal
ridge solve over them (``manifold_ridge``, :mod:`controller.adaptation.replay.manifold_ridge`).

The head maps frozen features ``x`` (C channels) to (cos, sin) of the phase:
``ŷ = θᵀ x̃`` with ``x̃ = [x, 1]`` and ``θ`` (C+1, 2). Its squared error over a set of
samples depends on the samples only through

    A = X̃ᵀX̃ (C+1, C+1),  B = X̃ᵀY (C+1, 2),  c = Σ‖y‖²,  n (count):

``Σ‖θᵀx̃ − y‖² = tr(θᵀAθ) − 2 tr(θᵀB) + c``. A bin therefore keeps these in place of its
raw samples (A symmetric, its upper triangle stored: 3,321 numbers for C = 80), a bin's
error under any head is one dot product, and the head minimising

    Σᵢ wᵢ ‖X̃ᵢθ − Yᵢ‖² + λ ‖θ − θ₀‖²

over every bin ``i`` (weights ``wᵢ``) with a proximal term to the current head ``θ₀``
is one (C+1)² solve: ``(Σ wᵢAᵢ + λI) θ = Σ wᵢBᵢ + λθ₀``. The weighted sums are kept up
to date as bins change (O(1) bins touched per update), so an update's cost does not grow
with the buffer apart from scoring every bin afresh (one matrix-vector product).

Each bin's statistics are held in float32 (rounded once, when the bin takes new data)
and the weighted sums in float64 over those rounded values: a snapshot holds exactly the
numbers the adapter computes with, so a resumed adapter continues bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: (cos, sin) error norm -> phase (% of the cycle): for a small angle e (rad) on the unit
#: circle the chord is e, i.e. e * 100 / 2π %. A bin's RMSE from its statistics is this
#: norm's RMSE: the phase error plus the output's radial error, never below |sin e| (the
#: nearest point of the ray at angle e), so it never shows a bin better served than it is.
PCT_PER_RAD = 100.0 / (2.0 * np.pi)


@dataclass(frozen=True)
class Stats:
    """The sufficient statistics of one set of samples (module docstring), float64."""

    a: FloatArray  # (P, P), P = C + 1
    b: FloatArray  # (P, 2)
    c: float
    n: float

    @classmethod
    def of(cls, features: NDArray[np.floating[Any]], targets: FloatArray) -> Stats:
        """Statistics of samples ``features`` (n, C) with (cos, sin) ``targets`` (n, 2)."""
        x = np.asarray(features, dtype=np.float64)
        xa = np.empty((len(x), x.shape[1] + 1))
        xa[:, :-1] = x
        xa[:, -1] = 1.0
        y = np.asarray(targets, dtype=np.float64)
        return cls(xa.T @ xa, xa.T @ y, float(np.sum(y * y)), float(len(x)))


def theta_of(w: FloatArray, b: FloatArray) -> FloatArray:
    """The head (w (2, C), b (2,)) as θ (C+1, 2)."""
    return np.concatenate([w, b[:, None]], axis=1).T


def sq_error(a: FloatArray, b: FloatArray, c: float, theta: FloatArray) -> float:
    """``Σ‖θᵀx̃ − y‖²`` from statistics (clamped at 0 against rounding)."""
    return max(0.0, float(np.sum(theta * (a @ theta)) - 2.0 * np.sum(theta * b) + c))


class StatsBuffer:
    """Every bin's statistics in preallocated float32 slots, and their weighted sums.

    Slot arrays: ``tri`` (m, T) the upper triangles of A (row-major, T = P(P+1)/2),
    ``xy`` (m, P, 2), ``yy`` (m,), ``n`` (m,) and ``updates`` (m,): how many two-cycle
    samples the bin's statistics hold (1 where a bin keeps only its newest). A bin's
    weight in the solve is ``1 / updates``: every bin counts as one update's data,
    however long its history (a bin walked for five minutes does not outweigh the
    others; its statistics are then its history's average).
    """

    def __init__(self, params: int, capacity: int = 16) -> None:
        self.params = params
        self._iu = np.triu_indices(params)
        t = len(self._iu[0])
        self.tri = np.zeros((capacity, t), dtype=np.float32)
        self.xy = np.zeros((capacity, params, 2), dtype=np.float32)
        self.yy = np.zeros(capacity)
        self.n = np.zeros(capacity)
        self.updates = np.zeros(capacity, dtype=np.int64)
        self.slots: dict[str, int] = {}
        #: Σ wᵢAᵢ, Σ wᵢBᵢ, Σ wᵢcᵢ, Σ wᵢnᵢ over the slots (float64).
        self.sum_a = np.zeros((params, params))
        self.sum_b = np.zeros((params, 2))
        self.sum_c = 0.0
        self.sum_n = 0.0
        # Off-diagonal entries appear twice in a full symmetric product.
        self._mult = np.where(self._iu[0] == self._iu[1], 1.0, 2.0)

    def __len__(self) -> int:
        return len(self.slots)

    def _grow(self) -> None:
        g = len(self.tri)
        self.tri = np.concatenate([self.tri, np.zeros_like(self.tri)])
        self.xy = np.concatenate([self.xy, np.zeros_like(self.xy)])
        self.yy = np.concatenate([self.yy, np.zeros(g)])
        self.n = np.concatenate([self.n, np.zeros(g)])
        self.updates = np.concatenate([self.updates, np.zeros(g, dtype=np.int64)])

    def full(self, slot: int) -> FloatArray:
        """Slot's A as a full symmetric float64 matrix."""
        a = np.zeros((self.params, self.params))
        a[self._iu] = self.tri[slot]
        return a + np.triu(a, 1).T

    def _weighted(self, slot: int) -> tuple[FloatArray, FloatArray, float, float]:
        w = 1.0 / self.updates[slot]
        return (
            w * self.full(slot),
            w * self.xy[slot].astype(np.float64),
            w * float(self.yy[slot]),
            w * float(self.n[slot]),
        )

    def _add_to_sums(self, slot: int, sign: float) -> None:
        a, b, c, n = self._weighted(slot)
        self.sum_a += sign * a
        self.sum_b += sign * b
        self.sum_c += sign * c
        self.sum_n += sign * n

    def put(self, key: str, stats: Stats, accumulate: bool) -> None:
        """Give bin ``key`` the statistics: added to its history (``accumulate``) or in
        place of it (the bin's newest data only)."""
        slot = self.slots.get(key)
        if slot is None:
            slot = len(self.slots)
            if slot == len(self.tri):
                self._grow()
            self.slots[key] = slot
            accumulate = False
        else:
            self._add_to_sums(slot, -1.0)
        tri, xy = stats.a[self._iu], stats.b
        if accumulate:
            tri = tri + self.tri[slot]
            xy = xy + self.xy[slot]
            self.yy[slot] += stats.c
            self.n[slot] += stats.n
            self.updates[slot] += 1
        else:
            self.yy[slot], self.n[slot], self.updates[slot] = stats.c, stats.n, 1
        self.tri[slot] = tri
        self.xy[slot] = xy
        self._add_to_sums(slot, 1.0)

    def rmse_pct(self, theta: FloatArray) -> dict[str, float]:
        """Every bin's (cos, sin) RMSE under θ as a phase RMSE (%): one product per bin."""
        m = len(self.slots)
        if m == 0:
            return {}
        outer = (theta @ theta.T)[self._iu] * self._mult
        quad = self.tri[:m].astype(np.float64) @ outer
        lin = np.einsum("mpj,pj->m", self.xy[:m].astype(np.float64), theta)
        sq = np.maximum(quad - 2.0 * lin + self.yy[:m], 0.0)
        rmse = np.sqrt(sq / np.maximum(self.n[:m], 1.0)) * PCT_PER_RAD
        return {key: float(rmse[slot]) for key, slot in self.slots.items()}

    def rmse_pct_of(self, key: str, theta: FloatArray) -> float:
        """One bin's RMSE (%) under θ (as :meth:`rmse_pct`)."""
        slot = self.slots[key]
        sq = sq_error(self.full(slot), self.xy[slot].astype(np.float64), self.yy[slot], theta)
        return float(np.sqrt(sq / max(self.n[slot], 1.0)) * PCT_PER_RAD)

    def state(self) -> dict[str, NDArray[Any]]:
        """The arrays a snapshot stores (slots in key order: ``keys`` in the bins' meta)."""
        m = len(self.slots)
        return {
            "st_tri": self.tri[:m],
            "st_xy": self.xy[:m],
            "st_yy": self.yy[:m],
            "st_n": self.n[:m],
            "st_up": self.updates[:m],
            "st_sum_a": self.sum_a[self._iu],  # symmetric: its upper triangle
            "st_sum_b": self.sum_b,
            "st_sum_cn": np.array([self.sum_c, self.sum_n]),
        }

    @classmethod
    def from_state(cls, arrays: dict[str, NDArray[Any]], keys: list[str]) -> StatsBuffer:
        """Rebuild from :meth:`state`'s arrays, slot i holding ``keys[i]``."""
        # T = P(P+1)/2 numbers in the triangle: P from T.
        params = int(round((np.sqrt(8 * arrays["st_sum_a"].size + 1) - 1) / 2))
        buf = cls(params, capacity=max(16, len(keys)))
        m = len(keys)
        if arrays["st_tri"].shape[0] != m:
            raise ValueError(f"statistics hold {arrays['st_tri'].shape[0]} bins, meta {m}")
        buf.tri[:m] = arrays["st_tri"]
        buf.xy[:m] = arrays["st_xy"]
        buf.yy[:m] = arrays["st_yy"]
        buf.n[:m] = arrays["st_n"]
        buf.updates[:m] = arrays["st_up"]
        buf.slots = {k: i for i, k in enumerate(keys)}
        upper = np.zeros((params, params))
        upper[buf._iu] = arrays["st_sum_a"]
        buf.sum_a = upper + np.triu(upper, 1).T
        buf.sum_b = np.array(arrays["st_sum_b"], dtype=np.float64)
        buf.sum_c, buf.sum_n = (float(v) for v in arrays["st_sum_cn"])
        return buf


def proximal_solve(
    a: FloatArray, b: FloatArray, theta0: FloatArray, alpha: float
) -> tuple[FloatArray, float]:
    """θ minimising ``tr(θᵀAθ) − 2tr(θᵀB) + λ‖θ − θ₀‖²`` with ``λ = alpha × mean of A's
    weight diagonal`` (the bias column left out of the mean, not of the penalty): the
    proximal pull scales with the data, so ``alpha`` is a fraction of the data's own
    weight, whatever the buffer's size. Returns (θ, λ)."""
    p = a.shape[0]
    lam = alpha * float(np.mean(np.diag(a)[:-1]))
    lam = max(lam, 1e-12)
    m = a + lam * np.eye(p)
    theta: FloatArray = np.asarray(np.linalg.solve(m, b + lam * theta0), dtype=np.float64)
    return theta, lam
