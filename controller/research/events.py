"""The evaluation's figures of assistance that follows the patient (protocols with events).

On a trial with events (:mod:`controller.core.events`, performed by
:mod:`controller.sim.events`) the loop's own gate (:class:`controller.control.assist.AssistGate`)
runs over the simulated trial, tick by tick, on the method's phase estimates, with the
torque guard's fade of the assist scale; the torque is the profile at the estimated
phase times that scale, against the same run without gating (scale 1). What is
measured, per trial and side (``results.json`` ``events.<method>``):

- ``torque_standing_rms_nm`` / ``torque_standing_peak_nm``: torque from 0.5 s after the
  last heel strike of a stop until walking resumes (and ``…_ungated`` beside them);
- ``wrong_direction_impulse_ratio``: per trip, the impulse of torque whose sign is not
  the sign of the profile at the true phase, over the trip's window, gated / ungated;
- ``steady_impulse_ratio``: the assistance impulse delivered in steady walking (outside
  every event's window, the first ``SETTLE_S`` of the trial and the ``REENGAGE_ALLOW_S``
  after walking resumes), gated / ungated;
- ``detection_f1``: event-level F1 of the gate's holds (a run of ticks not assisting)
  against the events' windows (a stop from its cue to walking resumed, a trip from the
  trip to ``TRIP_WINDOW_AFTER_S`` after the perturbed step): a window is found when a hold
  starts inside it (up to ``MATCH_TOLERANCE_S`` after it); a hold that starts outside
  every window is a false hold;
- ``false_holds_per_10min``: false holds per 10 minutes of steady walking;
- ``disengage_s`` / ``reengage_s``: from a stop's last heel strike to the scale in force
  below 5 %, and from walking resumed to the scale back above 95 %;
- ``confidence``: the mean confidence over steady walking, per trial (how it grows as
  the head personalizes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.control.assist import AssistGate, AssistState
from controller.control.torque import TorqueProfiles
from controller.core.config import AssistConfig

FloatArray = NDArray[np.float64]
#: Torque is judged on standing from this long after the last heel strike.
STANDING_FROM_S = 0.5
#: Not steady walking: the trial's first seconds (the gate waits for confident strides).
SETTLE_S = 6.0
#: Not steady walking: this long after walking resumes (re-engaging by design).
REENGAGE_ALLOW_S = 6.0
#: A hold may start this long after its window's end and still count as finding it.
MATCH_TOLERANCE_S = 0.5


@dataclass
class GateRun:
    """The gate over one side of a trial: per tick, the scale in force and the state."""

    scale: FloatArray
    assisting: NDArray[np.bool_]
    walking: NDArray[np.bool_]
    confidence: FloatArray


def run_gate(
    cfg: AssistConfig,
    hip_deg: FloatArray,
    est_pct: FloatArray,
    heel_strikes: NDArray[np.bool_],
    rate_hz: float,
    zeroed: bool = True,
    head_changes: Sequence[Sequence[int]] | None = None,
) -> list[GateRun]:
    """The loop's gate over a trial: ``hip_deg`` (n, 2) as the loop reads them,
    ``est_pct`` (n, 2) the phase estimates, ``heel_strikes`` (n, 2) the source's,
    ``head_changes`` per side the ticks a new head came into force."""
    n = len(hip_deg)
    gate = AssistGate(cfg, rate_hz, zeroed=zeroed)
    down = 1.0 / max(cfg.fade_out_s * rate_hz, 1.0)
    up = 1.0 / max(cfg.fade_in_s * rate_hz, 1.0)
    scale = np.zeros((n, 2))
    assisting = np.zeros((n, 2), dtype=bool)
    walking = np.zeros((n, 2), dtype=bool)
    conf = np.zeros((n, 2))
    in_force = [1.0, 1.0]
    hips = hip_deg.tolist()
    est = est_pct.tolist()
    hs = heel_strikes.tolist()
    changes = [set(c) for c in head_changes] if head_changes else [set(), set()]
    for k in range(n):
        for s in range(2):
            if k in changes[s]:
                gate.head_changed(s)
        want, _ = gate.update(k, (hips[k][0], hips[k][1]), (est[k][0], est[k][1]),
                              (hs[k][0], hs[k][1]))  # fmt: skip
        for s in range(2):
            f = in_force[s]
            f = max(want[s], f - down) if want[s] < f else min(want[s], f + up)
            in_force[s] = f
            scale[k, s] = f
            g = gate.sides[s]
            assisting[k, s] = g.state in (AssistState.ASSISTING, AssistState.OFF)
            walking[k, s] = g.walking
            conf[k, s] = g.confidence
    return [GateRun(scale[:, s], assisting[:, s], walking[:, s], conf[:, s]) for s in range(2)]


def interruptions(walking: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Ticks where a side stopped walking (its adaptation schedule is interrupted)."""
    w = walking.astype(np.int8)
    return np.flatnonzero(np.diff(w) == -1).astype(np.int64) + 1


@dataclass
class SideFigures:
    """One side of one trial with events."""

    standing_sq: list[float] = field(default_factory=list)
    standing_sq_ungated: list[float] = field(default_factory=list)
    standing_peak: float = 0.0
    standing_peak_ungated: float = 0.0
    wrong_impulse: list[tuple[float, float]] = field(default_factory=list)
    steady_impulse: tuple[float, float] = (0.0, 0.0)
    steady_s: float = 0.0
    found: int = 0
    missed: int = 0
    false_holds: int = 0
    disengage_s: list[float] = field(default_factory=list)
    reengage_s: list[float] = field(default_factory=list)
    confidence: float | None = None


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, stops, strict=True))


def side_figures(
    run: GateRun,
    est: FloatArray,
    truth: FloatArray,
    windows: Sequence[dict[str, Any]],
    profiles: TorqueProfiles,
    task: str,
    speed: FloatArray,
    rate_hz: float,
    side: int,
) -> SideFigures:
    """The event figures of one side of one trial (see the module)."""
    n = len(est)
    ungated = profiles.torque_nm(task, speed, est)
    gated = ungated * run.scale
    ref = profiles.torque_nm(task, speed, np.where(np.isfinite(truth), truth, np.nan))
    out = SideFigures()
    steady = np.ones(n, dtype=bool)
    steady[: round(SETTLE_S * rate_hz)] = False
    tol = round(MATCH_TOLERANCE_S * rate_hz)
    holds = _runs(~run.assisting)
    hold_starts = np.array([a for a, _ in holds], dtype=np.int64)
    matched = np.zeros(len(holds), dtype=bool)
    for w in windows:
        if w["kind"] == "trip" and w["side"] != side:
            steady[w["start"] : w["stop"]] = False
            continue
        a, b = int(w["at"]), int(w["stop"])
        steady[a : b + round(REENGAGE_ALLOW_S * rate_hz)] = False
        # A hold found it: one starting in the window (or running into it at its start).
        hit = [i for i, (s0, s1) in enumerate(holds) if (a <= s0 <= b + tol) or (s0 < a < s1)]
        matched[hit] = True
        if hit:
            out.found += 1
        else:
            out.missed += 1
        if w["kind"] == "stop":
            _stop_figures(out, w, run, gated, ungated, rate_hz, n)
        else:
            wrong_g = np.sign(gated[a:b]) * np.sign(ref[a:b]) < 0
            wrong_u = np.sign(ungated[a:b]) * np.sign(ref[a:b]) < 0
            out.wrong_impulse.append(
                (
                    float(np.abs(gated[a:b])[wrong_g].sum() / rate_hz),
                    float(np.abs(ungated[a:b])[wrong_u].sum() / rate_hz),
                )
            )
    first_ok = round(SETTLE_S * rate_hz)
    out.false_holds = int(np.sum(~matched & (hold_starts >= first_ok) & steady[hold_starts]))
    out.steady_impulse = (
        float(np.abs(gated[steady]).sum() / rate_hz),
        float(np.abs(ungated[steady]).sum() / rate_hz),
    )
    out.steady_s = float(steady.sum() / rate_hz)
    if steady.any():
        out.confidence = float(np.mean(run.confidence[steady]))
    return out


def _stop_figures(
    out: SideFigures,
    w: dict[str, Any],
    run: GateRun,
    gated: FloatArray,
    ungated: FloatArray,
    rate_hz: float,
    n: int,
) -> None:
    last, resume = int(w["last_heel_strike"]), int(w["resume"])
    a = last + round(STANDING_FROM_S * rate_hz)
    if a < resume:
        out.standing_sq.extend((gated[a:resume] ** 2).tolist())
        out.standing_sq_ungated.extend((ungated[a:resume] ** 2).tolist())
        out.standing_peak = max(out.standing_peak, float(np.abs(gated[a:resume]).max()))
        out.standing_peak_ungated = max(
            out.standing_peak_ungated, float(np.abs(ungated[a:resume]).max())
        )
    low = np.flatnonzero(run.scale[last:resume] < 0.05)
    if len(low):
        out.disengage_s.append(float(low[0] / rate_hz))
    if resume < n:
        back = np.flatnonzero(run.scale[resume:] > 0.95)
        if len(back):
            out.reengage_s.append(float(back[0] / rate_hz))


def summarise_events(
    figures: Sequence[SideFigures], by_trial: Sequence[float | None]
) -> dict[str, Any]:
    """``results.json`` ``events.<method>``: the figures over every side of every trial
    with events of every subject."""

    def ratio(pairs: Sequence[tuple[float, float]]) -> float | None:
        num = sum(p[0] for p in pairs)
        den = sum(p[1] for p in pairs)
        return round(num / den, 4) if den > 0 else None

    sq = [x for f in figures for x in f.standing_sq]
    sq_u = [x for f in figures for x in f.standing_sq_ungated]
    found = sum(f.found for f in figures)
    missed = sum(f.missed for f in figures)
    false = sum(f.false_holds for f in figures)
    f1 = 2 * found / (2 * found + false + missed) if found + false + missed else None
    steady_min = sum(f.steady_s for f in figures) / 60.0
    dis = [x for f in figures for x in f.disengage_s]
    re = [x for f in figures for x in f.reengage_s]
    return {
        "torque_standing_rms_nm": round(float(np.sqrt(np.mean(sq))), 4) if sq else None,
        "torque_standing_peak_nm": round(max(f.standing_peak for f in figures), 4),
        "torque_standing_rms_nm_ungated": round(float(np.sqrt(np.mean(sq_u))), 4) if sq_u else None,
        "torque_standing_peak_nm_ungated": round(max(f.standing_peak_ungated for f in figures), 4),
        "wrong_direction_impulse_ratio": ratio([p for f in figures for p in f.wrong_impulse]),
        "steady_impulse_ratio": ratio([f.steady_impulse for f in figures]),
        "detection_f1": round(f1, 4) if f1 is not None else None,
        "events_found": found,
        "events_missed": missed,
        "false_holds": false,
        "false_holds_per_10min": round(10.0 * false / steady_min, 3) if steady_min else None,
        "steady_walking_min": round(steady_min, 2),
        "disengage_s": round(float(np.mean(dis)), 3) if dis else None,
        "disengage_s_max": round(float(np.max(dis)), 3) if dis else None,
        "reengage_s": round(float(np.mean(re)), 3) if re else None,
        "confidence_by_trial": [None if c is None else round(c, 4) for c in by_trial],
    }
