"""The 3-d gait manifold: PCA of a resampled gait cycle plus the cycle's duration.

Paper, "Gait Manifold": cycles segmented at the reference side's heel strikes,
each side resampled to 50 samples and concatenated into a 100-d vector, projected on
the first two principal components of able-bodied data; the cycle duration is the
third axis. Replay bins are keyed by flooring this latent point on a grid.

We order the concatenation (ipsilateral, contralateral) so that one PCA, fit on both
sides' cycles of the symmetric able-bodied population, serves the left and the
right model alike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
SAMPLES_PER_SIDE = 50


def cycle_vector(hip_deg: FloatArray, start: int, stop: int, side: int) -> FloatArray:
    """Resample samples [start, stop] of both hips to 50 each: (ipsi, contra), 100-d."""
    seg = hip_deg[start : stop + 1]
    src = np.linspace(0.0, 1.0, len(seg))
    dst = np.linspace(0.0, 1.0, SAMPLES_PER_SIDE)
    ipsi = np.interp(dst, src, seg[:, side])
    contra = np.interp(dst, src, seg[:, 1 - side])
    return np.concatenate([ipsi, contra])


def cycles_of(
    hip_deg: FloatArray, heel_strikes: NDArray[np.int64], side: int, rate_hz: float
) -> tuple[FloatArray, FloatArray]:
    """All complete cycles of ``side``: vectors (n, 100) and durations (n,) in seconds."""
    hs = np.asarray(heel_strikes)
    if len(hs) < 2:
        return np.empty((0, 2 * SAMPLES_PER_SIDE)), np.empty(0)
    vecs = np.stack(
        [cycle_vector(hip_deg, a, b, side) for a, b in zip(hs[:-1], hs[1:], strict=True)]
    )
    return vecs, np.diff(hs) / rate_hz


@dataclass(frozen=True)
class GaitManifold:
    """PCA projection fit on able-bodied cycles."""

    mean: FloatArray  # (100,)
    components: FloatArray  # (2, 100)
    explained_variance_ratio: FloatArray  # (2,)

    @classmethod
    def fit(cls, vectors: FloatArray, n_components: int = 2) -> GaitManifold:
        mean = vectors.mean(axis=0)
        centred = vectors - mean
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        var = s**2
        # Fix the sign of each component so results do not flip between LAPACK builds.
        signs = np.sign(vt[:n_components, np.argmax(np.abs(vt[:n_components]), axis=1)].diagonal())
        comps = vt[:n_components] * signs[:, None]
        return cls(
            mean=mean, components=comps, explained_variance_ratio=var[:n_components] / var.sum()
        )

    def project(self, vectors: FloatArray) -> FloatArray:
        """(n, 100) -> (n, 2) principal-component scores (degrees)."""
        return np.asarray((np.atleast_2d(vectors) - self.mean) @ self.components.T)

    def latent(self, vectors: FloatArray, durations_s: FloatArray) -> FloatArray:
        """(n, 100), (n,) -> (n, 3): PC1, PC2, cycle duration (s)."""
        pcs = self.project(vectors)
        return np.column_stack([pcs, np.atleast_1d(durations_s)])

    def to_json(self) -> dict[str, object]:
        return {
            "mean": self.mean.tolist(),
            "components": self.components.tolist(),
            "explained_variance_ratio": self.explained_variance_ratio.tolist(),
            "samples_per_side": SAMPLES_PER_SIDE,
        }

    @classmethod
    def from_json(cls, data: dict[str, object]) -> GaitManifold:
        return cls(
            mean=np.asarray(data["mean"], dtype=np.float64),
            components=np.asarray(data["components"], dtype=np.float64),
            explained_variance_ratio=np.asarray(data["explained_variance_ratio"], dtype=np.float64),
        )

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json()) + "\n")

    @classmethod
    def load(cls, path: Path) -> GaitManifold:
        return cls.from_json(json.loads(path.read_text()))


def grid_key(latent: FloatArray, grid_pc: float, grid_duration_s: float) -> tuple[int, int, int]:
    """Bin key: floor(latent / grid interval) on each axis (paper, Algorithm 1)."""
    z = np.asarray(latent, dtype=np.float64)
    return (
        int(np.floor(z[0] / grid_pc)),
        int(np.floor(z[1] / grid_pc)),
        int(np.floor(z[2] / grid_duration_s)),
    )
