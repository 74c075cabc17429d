"""Live data of the dashboard: telemetry in, plot arrays out. Pure: no viser, no threads.

:class:`LiveBuffers` keeps the last seconds of a trial's telemetry
(:class:`controller.core.messages.TelemetryBatch`, rows of ``TELEMETRY_DTYPE``); the functions
below turn it into the arrays each chart draws. Legs are separate series wherever a chart
compares them. uPlot (the page's chart library) stops drawing a chart that receives NaN,
so every array returned here is finite; where a quantity is unknown (no truth on a real
device, no update yet) the function says so (``None``) instead of padding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.messages import (
    SIDES,
    TELEMETRY_DTYPE,
    BinInfo,
    LoopHealth,
    TelemetryBatch,
    UpdateReport,
    parse_bin_key,
)

FloatArray = NDArray[np.float64]
#: The torque reference: (task, speed m/s, phase % array) -> torque N·m array.
Reference = Callable[[str, float, FloatArray], FloatArray]

#: Length of the rolling time plots (s).
WINDOW_S = 10.0
#: Raw telemetry arrives at 100 samples/s; plotting every 4th keeps 250 points per line
#: (~27 per gait cycle: smooth enough, a quarter of the bytes to send and draw).
PLOT_DECIMATE = 4

# RMSE colour scale of the gait manifold (also written out in the page legend).
GREEN = (40, 160, 70)
YELLOW = (235, 200, 0)
RED = (205, 30, 30)
PURPLE = (130, 60, 170)
GREY = (150, 150, 150)


def rmse_colour(rmse_pct: float, low: float, high: float) -> tuple[int, int, int]:
    """Colour of a bin: green below the replay band, yellow->red inside it, purple above."""
    if not math.isfinite(rmse_pct):
        return GREY
    if rmse_pct < low:
        return GREEN
    if rmse_pct > high:
        return PURPLE
    f = (rmse_pct - low) / (high - low)
    return (
        round(YELLOW[0] + f * (RED[0] - YELLOW[0])),
        round(YELLOW[1] + f * (RED[1] - YELLOW[1])),
        round(YELLOW[2] + f * (RED[2] - YELLOW[2])),
    )


def phase_error_pct(est: FloatArray, truth: FloatArray) -> FloatArray:
    """Signed phase error on the circle: 99 % against 1 % is a 2 % error, not 98 %."""
    return np.asarray(np.mod(est - truth + 50.0, 100.0) - 50.0, dtype=np.float64)


def rms(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def fmt(x: float | None, digits: int = 1) -> str:
    return f"{x:.{digits}f}" if x is not None and math.isfinite(x) else "–"


# --- converting what arrives ----------------------------------------------------------
def legacy_batch(msg: Mapping[str, Any], trial_id: int = 0) -> TelemetryBatch:
    """A TelemetryBatch from the older dict telemetry (rows ``t, est L/R, truth L/R, cmd
    L/R``; one optional ``update``), so the page reads one type from either runtime."""
    rows = list(msg.get("samples") or [])
    samples = np.zeros(len(rows), dtype=TELEMETRY_DTYPE)
    for name in TELEMETRY_DTYPE.names or ():
        samples[name] = math.nan
    if rows:
        arr = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
        cols: tuple[str, ...] = ("t_s", "phase_left_pct", "phase_right_pct", "truth_left_pct")
        cols += ("truth_right_pct", "torque_left_nm", "torque_right_nm")
        for i, name in enumerate(cols[: arr.shape[1]]):
            samples[name] = arr[:, i]
    lp = dict(msg.get("loop") or {})
    loop = LoopHealth(
        ticks=int(lp.get("ticks", 0) or 0),
        missed_deadlines=int(lp.get("missed_deadlines", 0) or 0),
        period_ms=lp.get("period_ms"),
        compute_ms=lp.get("compute_ms"),
        jitter_p99_ms=lp.get("jitter_p99_ms"),
        updates=int(lp.get("updates", 0) or 0),
    )
    updates: tuple[UpdateReport, ...] = ()
    up = msg.get("update")
    if up:
        side = up.get("side")
        side = SIDES[side] if isinstance(side, int) else str(side)
        table = tuple(
            BinInfo(
                key=parse_bin_key(",".join(str(int(k)) for k in b["key"])) or (0, 0, 0),
                latent=(float(b["latent"][0]), float(b["latent"][1]), float(b["latent"][2])),
                rmse_pct=float(b["rmse_pct"]) if b.get("rmse_pct") is not None else math.nan,
            )
            for b in (up.get("bin_table") or [])
        )
        cur = up.get("current_latent")
        updates = (
            UpdateReport(
                side=side,
                latency_ms=float(up.get("latency_ms", math.nan)),
                t_s=float(up.get("t_s", samples["t_s"][-1] if rows else 0.0)),
                bins=int(up.get("bins", 0) or 0),
                replayed=tuple(str(r) for r in (up.get("replayed") or [])),
                bin_table=table,
                key=None,
                current_latent=(
                    (float(cur[0]), float(cur[1]), float(cur[2])) if cur else (math.nan,) * 3
                ),
            ),
        )
    return TelemetryBatch(trial_id=trial_id, samples=samples, loop=loop, updates=updates)


@dataclass(frozen=True)
class UpdatePoint:
    t_s: float
    side: str
    latency_ms: float


@dataclass
class LiveBuffers:
    """What the page keeps of one trial: the last ``window_s`` of samples, every update,
    each leg's latest bin table, replayed bins and current cycle, loop health.

    The buffers belong to the trial ``trial_id``: :meth:`ingest` takes only that trial's
    batches, so a ring that still holds the previous trial's telemetry (whose times run
    past the new trial's) never mixes into the plots. A new trial gets new buffers; only
    the bin tables (the visit's replay buffer, not the trial's) carry over."""

    trial_id: int | None = None
    window_s: float = WINDOW_S
    rate_hz: float = 100.0
    samples: NDArray[Any] = field(default_factory=lambda: np.zeros(0, dtype=TELEMETRY_DTYPE))
    last_t: float = -math.inf
    updates: list[UpdatePoint] = field(default_factory=list)
    bin_tables: dict[str, tuple[BinInfo, ...]] = field(default_factory=dict)
    replayed: dict[str, tuple[str, ...]] = field(default_factory=dict)
    current: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    loop: LoopHealth | None = None
    faults: list[str] = field(default_factory=list)

    def ingest(self, batches: Iterable[TelemetryBatch]) -> bool:
        """Take the samples newer than the last seen; True if the bins or updates changed."""
        new: list[NDArray[Any]] = []
        scene_changed = False
        for batch in batches:
            if batch.trial_id != self.trial_id:
                continue
            s = batch.samples
            if len(s) == 0 or float(s["t_s"][-1]) <= self.last_t:
                continue
            new.append(s[s["t_s"] > self.last_t])
            self.last_t = float(s["t_s"][-1])
            self.loop = batch.loop
            self.faults.extend(batch.faults)
            for up in batch.updates:
                self.updates.append(UpdatePoint(up.t_s, up.side, up.latency_ms))
                if up.bin_table:
                    self.bin_tables[up.side] = up.bin_table
                self.replayed[up.side] = up.replayed
                if all(math.isfinite(v) for v in up.current_latent):
                    self.current[up.side] = up.current_latent
                scene_changed = True
        if new:
            merged = np.concatenate([self.samples, *new])
            keep = merged["t_s"] >= self.last_t - self.window_s
            self.samples = merged[keep]
        return scene_changed

    def time_range(self) -> tuple[float, float] | None:
        """The trial times (s) the plots hold now, first and last sample."""
        t = self.samples["t_s"]
        t = t[np.isfinite(t)]
        return (float(t[0]), float(t[-1])) if t.size else None


# --- charts ---------------------------------------------------------------------------
@dataclass(frozen=True)
class TorqueSeries:
    """One leg's torque chart: commanded, and the reference where the true phase is known."""

    t_s: FloatArray
    commanded_nm: FloatArray
    #: The assistance profile at the true phase; None without truth (a real device).
    reference_nm: FloatArray | None
    rmse_nm: float


def _decimate(n: int, decimate: int) -> slice:
    return slice(None, None, max(1, decimate))


def torque_series(
    samples: NDArray[Any],
    task: str,
    speed_mps: float,
    reference: Reference,
    decimate: int = PLOT_DECIMATE,
) -> dict[str, TorqueSeries] | None:
    """Per leg, commanded against reference torque; None with fewer than 2 usable rows."""
    out: dict[str, TorqueSeries] = {}
    for side in SIDES:
        t = samples["t_s"]
        cmd = samples[f"torque_{side}_nm"]
        truth = samples[f"truth_{side}_pct"]
        ok = np.isfinite(t) & np.isfinite(cmd)
        has_truth = bool(np.any(ok & np.isfinite(truth)))
        if has_truth:
            ok &= np.isfinite(truth)
        if int(ok.sum()) < 2:
            return None
        t, cmd = t[ok].astype(np.float64), cmd[ok].astype(np.float64)
        ref = reference(task, speed_mps, truth[ok].astype(np.float64)) if has_truth else None
        d = _decimate(len(t), decimate)
        out[side] = TorqueSeries(
            t_s=t[d],
            commanded_nm=cmd[d],
            reference_nm=np.asarray(ref, dtype=np.float64)[d] if ref is not None else None,
            rmse_nm=rms(cmd - ref) if ref is not None else math.nan,
        )
    return out


@dataclass(frozen=True)
class PhaseSeries:
    t_s: FloatArray
    estimate_pct: dict[str, FloatArray]
    #: None without truth (a real device).
    truth_pct: dict[str, FloatArray] | None
    rmse_pct: dict[str, float]


def phase_series(samples: NDArray[Any], decimate: int = PLOT_DECIMATE) -> PhaseSeries | None:
    """Estimated (and true) phase per leg on one time axis; None with < 2 usable rows."""
    t = samples["t_s"]
    est = {side: samples[f"phase_{side}_pct"] for side in SIDES}
    truth = {side: samples[f"truth_{side}_pct"] for side in SIDES}
    ok = np.isfinite(t) & np.isfinite(est["left"]) & np.isfinite(est["right"])
    has_truth = bool(np.any(ok & np.isfinite(truth["left"]) & np.isfinite(truth["right"])))
    if has_truth:
        ok &= np.isfinite(truth["left"]) & np.isfinite(truth["right"])
    if int(ok.sum()) < 2:
        return None
    d = _decimate(int(ok.sum()), decimate)
    rmse = {
        side: rms(phase_error_pct(est[side][ok], truth[side][ok])) if has_truth else math.nan
        for side in SIDES
    }
    return PhaseSeries(
        t_s=t[ok].astype(np.float64)[d],
        estimate_pct={side: est[side][ok].astype(np.float64)[d] for side in SIDES},
        truth_pct=(
            {side: truth[side][ok].astype(np.float64)[d] for side in SIDES} if has_truth else None
        ),
        rmse_pct=rmse,
    )


@dataclass(frozen=True)
class LatencySeries:
    """Update latency per leg on one trial-time axis (the union of both legs' updates).

    Each leg's line passes through its own updates; at the other leg's update times it is
    linearly interpolated (before its first / after its last update, held flat), since
    the chart needs a value for every x. ``points`` holds the measured points only."""

    t_s: FloatArray
    latency_ms: dict[str, FloatArray]
    points: dict[str, tuple[FloatArray, FloatArray]]
    count: dict[str, int]
    last: UpdatePoint
    max_ms: float


def latency_series(updates: Sequence[UpdatePoint]) -> LatencySeries | None:
    """None until both legs have an update (the page then states the counts in text)."""
    ups = [u for u in updates if math.isfinite(u.latency_ms) and math.isfinite(u.t_s)]
    per = {side: [u for u in ups if u.side == side] for side in SIDES}
    if not ups or not all(per.values()):
        return None
    t = np.unique(np.asarray([u.t_s for u in ups], dtype=np.float64))
    lines: dict[str, FloatArray] = {}
    points: dict[str, tuple[FloatArray, FloatArray]] = {}
    for side, rows in per.items():
        rows = sorted(rows, key=lambda u: u.t_s)
        ts = np.asarray([u.t_s for u in rows], dtype=np.float64)
        ms = np.asarray([u.latency_ms for u in rows], dtype=np.float64)
        lines[side] = np.asarray(np.interp(t, ts, ms), dtype=np.float64)
        points[side] = (ts, ms)
    if len(t) < 2:
        t = np.array([t[0], t[0] + 1e-3])
        lines = {side: np.repeat(v, 2) for side, v in lines.items()}
    return LatencySeries(
        t_s=t,
        latency_ms=lines,
        points=points,
        count={side: len(rows) for side, rows in per.items()},
        last=ups[-1],
        max_ms=float(max(u.latency_ms for u in ups)),
    )


@dataclass(frozen=True)
class BinQuantiles:
    """Each leg's bin RMSEs, worst first, as a function of the fraction of its bins.

    The legs hold different numbers of bins; on a common x of "fraction of the leg's bins"
    (0 = worst, 1 = best) both sorted curves are drawn as series of one chart."""

    fraction: FloatArray
    rmse_pct: dict[str, FloatArray]
    counts: dict[str, int]
    in_band: dict[str, int]


def bin_quantiles(
    bin_tables: Mapping[str, Sequence[BinInfo]], low: float, high: float, points: int = 41
) -> BinQuantiles | None:
    """None until every leg has at least one scored bin."""
    values = {
        side: np.sort(
            np.asarray(
                [b.rmse_pct for b in bin_tables.get(side, ()) if math.isfinite(b.rmse_pct)],
                dtype=np.float64,
            )
        )[::-1]
        for side in SIDES
    }
    if any(v.size == 0 for v in values.values()):
        return None
    x = np.linspace(0.0, 1.0, points)
    curves = {}
    for side, v in values.items():
        xs = np.linspace(0.0, 1.0, v.size) if v.size > 1 else np.array([0.0])
        curves[side] = np.asarray(
            np.interp(x, xs, v) if v.size > 1 else np.full(points, v[0]), dtype=np.float64
        )
    return BinQuantiles(
        fraction=x,
        rmse_pct=curves,
        counts={side: int(v.size) for side, v in values.items()},
        in_band={side: int(np.sum((v > low) & (v < high))) for side, v in values.items()},
    )


def loop_text(loop: LoopHealth | None, refresh_hz: float, scheduling: str | None = None) -> str:
    lp = loop
    return (
        f"**Scheduling:** {scheduling or '–'}  \n"
        f"**Missed deadlines:** {lp.missed_deadlines if lp else '–'} of "
        f"{lp.ticks if lp else '–'} ticks · **jitter p99:** "
        f"{fmt(lp.jitter_p99_ms if lp else None, 2)} ms  \n"
        f"period {fmt(lp.period_ms if lp else None, 2)} ms · compute "
        f"{fmt(lp.compute_ms if lp else None, 2)} ms/tick · weight updates "
        f"{lp.updates if lp else '–'} · dashboard refresh {fmt(refresh_hz)} Hz  \n"
        f"**Stalls:** {lp.stalls if lp else '–'} (longest "
        f"{fmt(lp.longest_stall_ms if lp else None, 0)} ms; torque fades in again)  \n"
        "*A missed deadline is a 10 ms tick that ran late; torque holds its last value.*"
    )
