"""Mid-level assistance: gait phase -> hip torque, per task, scaled with speed.

Profiles live as data in ``configs/torque_profiles/{LG,RA,RD}.csv`` (columns
``phase_pct,torque_nm``, flexion positive, at the reference speed of 1.0 m/s) and are
evaluated with a periodic cubic spline (:class:`PeriodicCubicSpline`, NumPy only: the
controller process loads no SciPy; equal to ``scipy.interpolate.CubicSpline(...,
bc_type="periodic")``, which the tests check). The paper took LG and RA splines from Franks
et al. 2022 (IEEE TNSRE 30:2494) and extrapolated RD by scaling LG with the ratio of
RD to LG biological moments; it scaled every profile linearly with speed. Franks'
splines are not published as numbers, so the shipped files are built by
:func:`build_profiles` from the data we do have, and the same rules:

- LG: 20 % of the normative biological hip moment at 1.0 m/s (Schwartz 2008, shipped
  in controller/data; speed from controller.sim.normative's mapping) for a 70 kg user
  (the paper's subjects: 68.3 kg). Hip exoskeletons assist with a fraction of the
  biological moment: Franks' optimized hip profiles peaked near 0.1-0.2 N·m/kg.
- RA (5 deg): the extension part x 1.6 and the flexion part x 1.2 - the increase of
  the biological hip extensor moment in early stance and flexor moment in late stance
  going up a ~5-8 deg slope (Lay, Hass & Gregor 2006, J Biomech 39:1621; McIntosh et
  al. 2006, J Biomech 39:2491).
- RD (5 deg): LG with the extension part x 0.7 and the flexion part x 1.0 (Lay et al.
  2006: the hip extensor moment falls walking downhill; the late-stance flexor moment
  changes little) - the paper's "scale LG by the RD/LG moment ratio".

Torque at speed v: profile x v / 1.0 m/s, then clamped to the configured limit.
"""

from __future__ import annotations

import csv
import functools
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from controller.core.tasks import TASK_NAMES, Task

FloatArray = NDArray[np.float64]
REFERENCE_SPEED_MPS = 1.0
USER_MASS_KG = 70.0
ASSIST_FRACTION = 0.2
#: Per task (controller.core.tasks): (extension, flexion) scale of the reference profile. A
#: task added to the table without its scales fails the first build, by name.
TASK_SCALES: dict[Task, tuple[float, float]] = {
    Task.LG: (1.0, 1.0),
    Task.RA: (1.6, 1.2),
    Task.RD: (0.7, 1.0),
}


def build_profiles() -> dict[str, FloatArray]:
    """The shipped profiles at the reference speed: task -> torque (N·m) at 0, 2, ..., 100 %."""
    # Imported here: only building the shipped files needs the normative data, and the
    # hardware path (device = "can") must load nothing of the simulator.
    from controller.sim import normative

    phase = np.arange(0, 101, 2) / 100.0
    extensor = normative.hip_moment_nm_per_kg(phase, REFERENCE_SPEED_MPS)
    flexion_torque = -ASSIST_FRACTION * USER_MASS_KG * extensor
    out = {}
    for task in Task:
        ext, flex = TASK_SCALES[task]
        scale = np.where(flexion_torque < 0.0, ext, flex)
        out[task.value] = np.round(flexion_torque * scale, 4)
    return out


def write_profiles(directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    phase = np.arange(0, 101, 2)
    for task, torque in build_profiles().items():
        with (directory / f"{task}.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(("phase_pct", "torque_nm"))
            for p, t in zip(phase, torque, strict=True):
                w.writerow((int(p), f"{t:.4f}"))


class PeriodicCubicSpline:
    """The periodic cubic spline through ``(x, y)`` (``y[-1] == y[0]``): C2 everywhere,
    the first and second derivatives equal at both ends - the one spline SciPy's
    ``CubicSpline(x, y, bc_type="periodic")`` also computes (de Boor, "A Practical
    Guide to Splines", ch. IV: the cyclic tridiagonal system in the knots' second
    derivatives). Solved once at load (a dense solve of ``len(x) - 1`` unknowns);
    evaluation is a search and a cubic per point, for ``x[0] <= v <= x[-1]``."""

    def __init__(self, x: FloatArray, y: FloatArray) -> None:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or x.shape != y.shape or x.size < 3 or np.any(np.diff(x) <= 0):
            raise ValueError(
                "a periodic spline needs >= 3 strictly increasing knots and as many values"
            )
        if y[-1] != y[0]:
            raise ValueError(f"a periodic spline needs y[-1] == y[0], got {y[-1]} and {y[0]}")
        n = x.size - 1  # intervals; knots 0..n-1 are the unknowns (knot n is knot 0)
        h = np.diff(x)
        slope = np.diff(y) / h
        a = np.zeros((n, n))
        rhs = np.empty(n)
        for i in range(n):
            prev = (i - 1) % n
            a[i, prev] += h[prev]
            a[i, i] += 2.0 * (h[prev] + h[i])
            a[i, (i + 1) % n] += h[i]
            rhs[i] = 6.0 * (slope[i] - slope[prev])
        m = np.linalg.solve(a, rhs)
        m1 = np.roll(m, -1)
        self.x = x
        # Per interval: y + c1 t + c2 t^2 + c3 t^3, t = v - x[i].
        self._c = np.stack(
            [y[:-1], slope - h * (2.0 * m + m1) / 6.0, m / 2.0, (m1 - m) / (6.0 * h)]
        )

    def __call__(self, v: FloatArray) -> FloatArray:
        v = np.asarray(v, dtype=np.float64)
        i = np.clip(np.searchsorted(self.x, v, side="right") - 1, 0, self._c.shape[1] - 1)
        t = v - self.x[i]
        c = self._c[:, i]
        return np.asarray(((c[3] * t + c[2]) * t + c[1]) * t + c[0], dtype=np.float64)


class TorqueProfiles:
    """Phase -> torque for each task, linear in speed, clamped to the limit."""

    def __init__(self, tables: Mapping[str, tuple[FloatArray, FloatArray]], limit_nm: float):
        self.limit_nm = limit_nm
        self._splines: dict[str, PeriodicCubicSpline] = {}
        for task, (phase_pct, torque_nm) in tables.items():
            torque = np.asarray(torque_nm, dtype=np.float64).copy()
            torque[-1] = torque[0]  # periodic: 100 % is the next cycle's 0 %
            self._splines[task] = PeriodicCubicSpline(phase_pct, torque)

    @classmethod
    @functools.cache
    def load(cls, directory: Path, limit_nm: float) -> TorqueProfiles:
        tables = {}
        for task in TASK_NAMES:
            path = directory / f"{task}.csv"
            if not path.exists():
                raise FileNotFoundError(f"torque profile missing: {path}")
            data = np.loadtxt(path, delimiter=",", skiprows=1)
            tables[task] = (data[:, 0], data[:, 1])
        return cls(tables, limit_nm)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self._splines)

    def torque_nm(
        self, task: str, speed_mps: float | FloatArray, phase_pct: FloatArray
    ) -> FloatArray:
        """Assistance torque (flexion positive) at phase, never beyond the limit.

        A NaN phase (no estimate yet) gives zero torque.
        """
        spline = self._splines[task]
        phase = np.asarray(phase_pct, dtype=np.float64)
        ok = np.isfinite(phase)
        raw = np.zeros(phase.shape)
        speed = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), phase.shape)
        raw[ok] = spline(np.mod(phase[ok], 100.0)) * speed[ok] / REFERENCE_SPEED_MPS
        return np.clip(raw, -self.limit_nm, self.limit_nm)
