"""Whether to assist, per side and tick: a walking state, a confidence, an assist scale.

A phase estimator answers every tick, also when the patient stands still or trips: it
gives *a* phase for a posture it was never trained on, and the profile turns that phase
into torque (before this module: 4.6 N·m RMS on a standing patient's hip). Commercial
exoskeletons assist only in a detected walking state; Tourk et al. (2025, arXiv
2508.21221) turn assistance off when an ensemble of phase estimators disagrees on an
unfamiliar movement; Hsu, Gregg & Thomas (2024, IEEE RA-L 9:2104) show that simple
consistency checks recover estimators that get "lost" after a perturbation. The gate
here uses only what the loop has each tick, without torch and without a second model:

- **Walking** (per side): the hips move (both hips still - each one's range over the
  last ``still_window_s`` below ``still_range_deg`` and its mean near the standing zero,
  ``still_posture_deg`` - is standing: quiet-stance sway and sensor noise stay within
  about 3°, while walking hips are slow only at their turning points, far from the
  standing posture; without zeroing, the range over ``still_window_unzeroed_s`` alone),
  and a heel strike of
  that side came within ``step_gap_factor`` times its recent stride (a patient who
  stops takes no more steps; a shuffle without heel strikes is not walking either). A
  heel strike while the hips are still is not a step and is not counted.
- **Confidence** (per side, 0..1): two consistency checks of the estimate against what
  this patient's own last strides say. (1) The *clock*: the phase the time since the
  last heel strike gives at the recent stride length (plus the estimate's recent mean
  offset from its labels: a biased estimate is not an unsure one); an estimate that
  disagrees by more than ``disagree_pct`` has lost the gait. (2) The *template*: the hip
  angle the patient's recent confident strides had at the same estimated phase; a hip more than
  ``residual_deg`` from every angle the template takes within a few percent of that
  phase is a movement the estimate does not describe (a trip's elevated swing). Both
  use the patient's own gait, so as the head personalizes (visit
  by visit) its estimates agree better and the confidence rises.
- **Confident strides**: at each heel strike the stride just ended is scored against
  its own backward labels (the labels adaptation uses); a stride whose estimate, less
  its mean offset from them, spreads by more than ``stride_spread_pct`` (SD), or during
  which the confidence fell, is not confident.

The assist scale: 0 while not walking; 0 after a stop until ``confident_strides``
confident strides; ``reduced_scale`` from an unsure moment until ``confident_strides``
confident strides again; else 1. The torque guard fades to it (out within
``fade_out_s``, in over ``fade_in_s``) and slew-limits as always
(:class:`controller.control.safety.TorqueGuard`). The evaluation runs this same class
over its simulated trials (controller/research/events.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from controller.core.config import AssistConfig

FloatArray = NDArray[np.float64]
#: Bins of the per-side hip template (by phase).
TEMPLATE_BINS = 50
#: A template becomes usable after this many confident strides went into it.
TEMPLATE_MIN_STRIDES = 2
#: Weight of the newest confident stride in the template (an exponential mean).
TEMPLATE_WEIGHT = 0.3
#: An unsure reading must last this many ticks to count (one noisy tick is not a trip).
UNSURE_TICKS = 4
#: The template's tolerance in phase: a hip angle the template takes within this many
#: bins (2 % of the cycle each) of the estimated phase is familiar - an estimate a few
#: percent off, where the hip moves fast, is not a movement the estimate misses.
TEMPLATE_REACH_BINS = 3


class AssistState(StrEnum):
    """What the gate does for one side, in words a clinician reads."""

    ASSISTING = "assisting"
    STANDING = "held: patient standing"
    NO_STEPS = "held: no steps"
    STARTING = "held: waiting for confident strides"
    UNSURE = "reduced: estimate unsure"
    OFF = "gating off"


@dataclass
class SideGate:
    """The gate's per-side state."""

    last_hs: int | None = None
    strides: deque[int] | None = None
    confident: int = 0
    unsure_run: int = 0
    unsure_in_stride: bool = False
    reduced: bool = False
    after_stop: bool = True
    template_strides: int = 0
    confidence: float = 0.0
    state: AssistState = AssistState.NO_STEPS
    walking: bool = False


class AssistGate:
    """Walking state, confidence and assist scale of both sides, one tick at a time."""

    def __init__(self, cfg: AssistConfig, rate_hz: float, zeroed: bool = True) -> None:
        self.cfg = cfg
        self.rate_hz = rate_hz
        #: Zeroed at this donning: the standing posture is the hips' zero, and stillness
        #: near it is told within ``still_window_s``; otherwise the longer window alone.
        self.zeroed = zeroed
        window_s = cfg.still_window_s if zeroed else cfg.still_window_unzeroed_s
        self.window = max(2, round(window_s * rate_hz))
        self.max_stride = round(cfg.max_stride_s * rate_hz)
        self._hips = ([math.nan] * self.window, [math.nan] * self.window)
        self._range = cfg.still_range_deg if zeroed else cfg.still_range_unzeroed_deg
        self._n = 0
        self.sides = [SideGate(strides=deque(maxlen=3)) for _ in range(2)]
        # The estimate and hip angle of each side over the current stride (for scoring it).
        # (Python lists: written every tick, read as arrays once a stride.)
        self._est = [[math.nan] * (self.max_stride + 1) for _ in range(2)]
        self._hip = [[math.nan] * (self.max_stride + 1) for _ in range(2)]
        self._template = np.zeros((2, TEMPLATE_BINS))
        #: Per side and bin: the lowest and highest hip angle of the template within
        #: TEMPLATE_REACH_BINS of the bin.
        self._low = [[0.0] * TEMPLATE_BINS for _ in range(2)]
        self._high = [[0.0] * TEMPLATE_BINS for _ in range(2)]
        self._stride = [0.0, 0.0]
        #: The estimate's mean offset from the labels over the recent confident strides:
        #: the clock is compared with the estimate less this bias (a biased estimate is
        #: not an unsure one; personalization removes the bias itself).
        self._bias = [0.0, 0.0]
        self.still = False
        self.tick = -1
        self._prev_phase = [math.nan, math.nan]
        self._head_changed = [False, False]

    # --- one tick ---------------------------------------------------------------------
    def update(
        self,
        tick: int,
        hip_deg: tuple[float, float],
        phase_pct: tuple[float, float],
        heel_strikes: tuple[bool, bool],
    ) -> tuple[tuple[float, float], tuple[bool, bool]]:
        """The assist scale per side and the heel strikes that are steps (a heel strike
        while the hips are still is none)."""
        self.tick = tick
        i = self._n % self.window
        self._hips[0][i], self._hips[1][i] = hip_deg
        self._n += 1
        self.still = self._still()
        steps = (heel_strikes[0] and not self.still, heel_strikes[1] and not self.still)
        scale = (self._side(0, hip_deg[0], phase_pct[0], steps[0]),
                 self._side(1, hip_deg[1], phase_pct[1], steps[1]))  # fmt: skip
        return scale, steps

    def head_changed(self, side: int) -> None:
        """A new head came into force on ``side`` (an online update): the estimate may
        step. At the next tick the gate moves what it learned of the estimate (its
        offset from the clock, the template's phase axis) by that step, so a better
        head is not mistaken for a lost one."""
        self._head_changed[side] = True

    def _follow_head(self, s: int, phase: float) -> None:
        self._head_changed[s] = False
        prev, stride = self._prev_phase[s], self._stride[s]
        if not (math.isfinite(prev) and math.isfinite(phase) and stride > 0):
            return
        step = (phase - prev - 100.0 / stride + 50.0) % 100.0 - 50.0
        self._bias[s] += step
        shift = round(step / 100.0 * TEMPLATE_BINS)
        if shift:
            self._template[s] = np.roll(self._template[s], shift)
            self._envelope(s)

    def _still(self) -> bool:
        """Both hips still: each one's range over the window below ``still_range_deg``
        and, zeroed, its mean within ``still_posture_deg`` of the standing zero. (Walking
        hips are slow only near their turning points, far from standing, and never
        both at once; measured margins in docs/architecture.md.)"""
        if self._n < self.window:
            return False
        cfg = self.cfg
        for h in self._hips:
            lo, hi = min(h), max(h)
            if not (hi - lo < self._range):  # NaN compares False: not still
                return False
            if self.zeroed and abs(sum(h) / len(h)) > cfg.still_posture_deg:
                return False
        return True

    def _side(self, s: int, hip: float, phase: float, step: bool) -> float:
        g, cfg = self.sides[s], self.cfg
        if self._head_changed[s]:
            self._follow_head(s, phase)
        self._prev_phase[s] = phase
        if step:
            self._end_stride(s)
        offset = -1 if g.last_hs is None else self.tick - g.last_hs
        if 0 <= offset <= self.max_stride:
            self._est[s][offset] = phase
            self._hip[s][offset] = hip
        stride = self._stride[s] if g.strides else None
        gap_limit = cfg.step_gap_factor * stride if stride else float(self.max_stride)
        g.walking = not self.still and g.last_hs is not None and offset < gap_limit
        if not g.walking:
            # A new bout starts at the next heel strike: no stride spans the stop.
            g.last_hs = None
            if g.strides is not None:
                g.strides.clear()
            g.after_stop, g.confident, g.reduced, g.confidence = True, 0, False, 0.0
            g.unsure_in_stride = False
            g.state = AssistState.STANDING if self.still else AssistState.NO_STEPS
            return self._scale(g, 0.0)
        g.confidence = self._confidence(s, g, hip, phase, offset, stride)
        g.unsure_run = g.unsure_run + 1 if g.confidence < 0.5 else 0
        if g.unsure_run >= UNSURE_TICKS:
            g.unsure_in_stride = True
            g.confident = 0
            g.reduced = not g.after_stop
        if g.after_stop:
            g.state = AssistState.STARTING
            return self._scale(g, 0.0)
        if g.reduced:
            g.state = AssistState.UNSURE
            return self._scale(g, cfg.reduced_scale)
        g.state = AssistState.ASSISTING
        return self._scale(g, 1.0)

    def _scale(self, g: SideGate, value: float) -> float:
        if not self.cfg.enabled:
            g.state = AssistState.OFF
            return 1.0
        return value

    def _confidence(
        self, s: int, g: SideGate, hip: float, phase: float, offset: int, stride: float | None
    ) -> float:
        """0..1: the estimate's agreement with the stride clock and the hip template."""
        if stride is None or not math.isfinite(phase):
            return 0.0
        cfg = self.cfg
        clock = 100.0 * offset / stride + self._bias[s]
        disagree = abs((phase - clock + 50.0) % 100.0 - 50.0)
        c = _ramp(disagree, cfg.disagree_pct)
        if offset > 1.3 * stride:  # a step is overdue: the clock cannot vouch for it
            c = min(c, _ramp(100.0 * offset / stride - 100.0, cfg.disagree_pct))
        if g.template_strides >= TEMPLATE_MIN_STRIDES:
            b = int(phase / 100.0 * TEMPLATE_BINS) % TEMPLATE_BINS
            outside = max(0.0, self._low[s][b] - hip, hip - self._high[s][b])
            c = min(c, _ramp(outside, cfg.residual_deg))
        return c

    def _end_stride(self, s: int) -> None:
        """A heel strike of side ``s``: score the stride it ends, learn from it."""
        g = self.sides[s]
        assert g.strides is not None
        prev, g.last_hs = g.last_hs, self.tick
        length = None if prev is None else self.tick - prev
        expected = self._stride[s] if g.strides else None
        early = 1.0 - self.cfg.disagree_pct / 100.0
        if length is not None and expected and length < early * expected:
            # A step well before the stride clock expected it (a trip's lowering
            # strategy puts the foot down at once): the stride was not the gait's.
            g.unsure_in_stride = True
            g.reduced = not g.after_stop
        ok = False
        if length is not None and 2 <= length <= self.max_stride:
            g.strides.append(length)
            self._stride[s] = float(np.median(g.strides))
            est = np.array(self._est[s][:length])
            labels = 100.0 * np.arange(length) / length
            err = (est - labels + 50.0) % 100.0 - 50.0
            spread = float(np.nanstd(err)) if np.isfinite(err).any() else math.inf
            ok = spread <= self.cfg.stride_spread_pct and not g.unsure_in_stride
            if ok:
                bias = float(np.nanmean(err))
                self._bias[s] = (
                    bias
                    if g.template_strides == 0
                    else ((1.0 - TEMPLATE_WEIGHT) * self._bias[s] + TEMPLATE_WEIGHT * bias)
                )
                self._learn_template(s, est, np.array(self._hip[s][:length]))
        g.unsure_in_stride = False
        g.confident = g.confident + 1 if ok else 0
        if g.confident >= self.cfg.confident_strides:
            g.after_stop, g.reduced = False, False
        self._est[s] = [math.nan] * (self.max_stride + 1)
        self._hip[s] = [math.nan] * (self.max_stride + 1)

    def _learn_template(self, s: int, est: FloatArray, hip: FloatArray) -> None:
        """The hip angle of a confident stride by its *estimated* phase: the template
        asks whether (hip, estimate) looks like the recent strides' pairs, whatever the
        estimate's bias."""
        ok = np.isfinite(hip) & np.isfinite(est)
        if not ok.any():
            return
        bins = (np.mod(est[ok], 100.0) / 100.0 * TEMPLATE_BINS).astype(np.int64) % TEMPLATE_BINS
        sums = np.bincount(bins, weights=hip[ok], minlength=TEMPLATE_BINS)
        counts = np.bincount(bins, minlength=TEMPLATE_BINS)
        mean = np.where(counts > 0, sums / np.maximum(counts, 1), self._template[s])
        g = self.sides[s]
        w = 1.0 if g.template_strides == 0 else TEMPLATE_WEIGHT
        self._template[s] = (1.0 - w) * self._template[s] + w * mean
        self._envelope(s)
        g.template_strides += 1

    def _envelope(self, s: int) -> None:
        t = self._template[s]
        reach = [np.roll(t, k) for k in range(-TEMPLATE_REACH_BINS, TEMPLATE_REACH_BINS + 1)]
        self._low[s] = np.min(reach, axis=0).tolist()
        self._high[s] = np.max(reach, axis=0).tolist()

    # --- what the loop reports ----------------------------------------------------------
    def states(self) -> tuple[str, str]:
        return self.sides[0].state.value, self.sides[1].state.value


def _ramp(value: float, limit: float) -> float:
    """1 up to half ``limit``, 0 from 1.5 x ``limit``, linear between."""
    return min(1.0, max(0.0, 1.5 - value / limit))
