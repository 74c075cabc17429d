"""Heel strikes from the hip encoders alone: a causal detector for the 100 Hz loop.

The paper takes heel strikes from a treadmill force plate and names that as its main
limitation; every adaptation is triggered by, and labelled from, heel strikes. This
module gives the controller a second source that needs nothing beyond the two hip
encoders the exoskeleton already has, selectable instead of the force plate
(``--heel-strikes kinematic``), and a way to measure its timing against a reference
(:func:`timing_error`).

Method: the late-swing hip flexion maximum ("maximum flexion angle", MFA)
-------------------------------------------------------------------------
In walking the hip flexes through swing, reaches its maximum flexion in late swing
(about 85-90 % of the cycle), and extends a few degrees in terminal swing before the
heel touches down (Winter, "The Biomechanics and Motor Control of Human Gait", 2nd ed.,
1991; Perry & Burnfield, "Gait Analysis: Normal and Pathological Function", 2nd ed.,
2010, ch. 2 and 8). The sign change of the thigh's angular velocity from flexion to
extension in late swing is therefore a proxy for heel strike that precedes it
(Grimmer et al. 2019, "Stance and swing detection based on the angular velocity of lower
limb segments during walking", Front Neurorobot 13:57, treadmill walking at 0.5-2.1 m/s
and -10..+10 deg inclines), and the hip-encoder MFA detector is the state-of-the-art
baseline for portable hip exoskeletons against which Livolsi et al. benchmark their
encoder-only gait segmentation ("A novel wavelet-based gait segmentation method for a
portable hip exoskeleton", IEEE Trans Robot 38, 2022).

One :class:`KinematicHeelStrikeDetector` runs per side, on that side's hip angle
(flexion positive). Each tick, in O(1) and with plain floats:

1. **Smoothing.** A second-order Butterworth low-pass at 6 Hz, the cut-off commonly
   used for walking kinematics (Winter, "Biomechanics and Motor Control of Human
   Movement", 4th ed., 2009, ch. 2: residual analysis puts walking kinematics below
   ~6 Hz). Its group delay at gait frequencies (~38 ms) is known exactly; the peak
   times used for the stride estimate and the optional lead are corrected for it.
2. **Adaptive levels.** Running (exponential, time constant 1.5 strides) estimates of
   the angle's mean and mean absolute deviation give the level and the excursion of the
   current gait (peak-to-peak excursion ~ pi x MAD for a near-sinusoid). Scaled to the
   stride, their ripple is the same small fraction of the excursion at every cadence,
   and they follow changes of speed, incline, posture and cuff fit within a few
   strides, with no per-subject calibration. (An abrupt drop of both level and
   excursion, such as a stiff-knee side going straight from a 10 deg ascent into a
   10 deg descent, costs two or three strides while they settle.)
3. **One peak per stride.** A three-state machine: after the angle has been below the
   mean (stance extension), it *arms* when it rises above ``mean + 0.2 x excursion``
   (swing flexion) and tracks the maximum. The maximum is *confirmed* - the velocity
   sign change from flexion to extension, made robust - once nothing higher has come
   for 50 ms and the angle has fallen 0.5 deg below it. Small wiggles in stance never
   reach the arming level; soft-tissue and strap artefact on the flat top of the curve
   (Stagni et al. 2005, Clin Biomech 20:320) cannot confirm a false maximum that the
   next samples exceed; a second, smaller re-flexion
   in terminal swing cannot count because the angle must first return below the mean.
   A maximum still rising 1.5 s after arming is not a swing and is dropped.
4. **Refractory period.** A confirmed peak less than half the recent stride time after
   the previous one is rejected. Stride time is the median of the last three
   peak-to-peak intervals, each clamped to physiological walking bounds, 0.7-3.0 s
   (0.7 s: fast walking at a cadence of ~170 steps/min; 3.0 s: the slowest treadmill
   walking, ~0.2 m/s, and slow hemiparetic gait).
5. **Declaration.** Heel strike is declared on the tick the peak is confirmed (50 ms
   or more after it): causal, nothing is scheduled ahead. The MFA precedes initial
   contact and the confirmation delay partly offsets that; the bias that remains
   depends on the person, the task and the speed, and is measured, not assumed (see
   :func:`timing_error`). An optional constant ``lead_fraction`` of the stride moves
   the declaration to ``peak + lead_fraction x stride`` (never before the
   confirmation). The default, 0, is the published MFA detector. A lead is a
   per-patient calibration against a force plate in a short session rather than a
   population constant: the normative interval (maximum near the end of mid-swing,
   ~87 % of the cycle in Perry & Burnfield's phases) does not carry over to gait whose
   flexion peak has another shape, such as a stiff-knee paretic side.
6. **Gating.** No event while the excursion estimate is below 6 deg: a few times
   encoder noise and postural sway, and below the hip excursion of any walking,
   including a slow, stiff-knee paretic side, so a still or flat signal never fires.
   A non-finite or implausible sample (|angle| > 180 deg) is skipped: it changes no
   state and never fires; a gap longer than 0.5 s restarts the detector (the levels it
   held are stale).

Nothing here is fitted to the simulator: every constant is the physiological or
signal-processing value given above, and each is a constructor argument. Each side is
tracked independently, so asymmetric (hemiparetic) gait, where the two sides' cycles
differ, needs nothing special.

:func:`detect_heel_strikes` runs the same detector over a whole recording (exactly the
indices the streaming detector declares); :func:`timing_error` pairs detections with
reference heel strikes and reports the bias and spread, in the convention of the gait
event literature (detected - true; negative = early). :func:`refine_heel_strikes` re-times
the labels of an update retrospectively, optionally fused with the other hip's extension
maximum (``[heel_strikes] contralateral_fusion``, off by default: the able-bodied timing
between the hips does not hold in the emulated hemiplegic gait; see its docstring).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypedDict

import numpy as np
import numpy.ma  # noqa: F401  (NumPy imports it lazily in a function the labels use: at load, never in a tick)
from numpy.typing import NDArray

IntArray = NDArray[np.int64]

# States of the one-peak-per-stride machine.
_WAIT_LOW = 0  # after a peak (or at start): wait for the angle to go below the mean
_LOW = 1  # below the mean seen: wait for the arming level
_TRACK = 2  # armed: track the maximum until it is confirmed


def _butter2_lowpass(cutoff_hz: float, rate_hz: float) -> tuple[float, float, float, float, float]:
    """Second-order Butterworth low-pass by the bilinear transform (pre-warped).

    Returns (b0, b1, b2, a1, a2) of y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1]
    - a2 y[n-2].
    """
    k = math.tan(math.pi * cutoff_hz / rate_hz)
    q = math.sqrt(2.0)
    norm = 1.0 / (1.0 + q * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - q * k + k * k) * norm


def _dc_group_delay_samples(b: tuple[float, ...], a: tuple[float, ...]) -> float:
    """Group delay of B(z)/A(z) at zero frequency, in samples.

    For H(z) = sum b_n z^-n / sum a_n z^-n the delay at w -> 0 is
    sum(n b_n)/sum(b_n) - sum(n a_n)/sum(a_n); at the gait fundamental (~1 Hz, far
    below the 6 Hz cut-off) the delay is within a fraction of a millisecond of it.
    """
    nb = sum(i * c for i, c in enumerate(b)) / sum(b)
    na = sum(i * c for i, c in enumerate(a)) / sum(a)
    return nb - na


class KinematicHeelStrikeDetector:
    """Causal heel-strike detector for one side, from that side's hip flexion angle.

    Call :meth:`push` once per control tick with the hip angle in degrees (flexion
    positive); it returns True on the tick it declares a heel strike of that side.
    O(1) per tick, no allocation. See the module docstring for the method and the
    sources of every default.
    """

    __slots__ = (
        "rate_hz",
        "lead_fraction",
        "refractory_fraction",
        "min_stride_s",
        "max_stride_s",
        "initial_stride_s",
        "arm_fraction",
        "min_drop_deg",
        "min_excursion_deg",
        "max_abs_deg",
        "_b0",
        "_b1",
        "_b2",
        "_a1",
        "_a2",
        "_delay_ticks",
        "level_tau_strides",
        "_level_alpha",
        "_min_window_ticks",
        "_max_gap_ticks",
        "_min_stride_ticks",
        "_max_stride_ticks",
        "_max_rise_ticks",
        "_tick",
        "_last_finite_tick",
        "_n_finite",
        "_z1",
        "_z2",
        "_mean",
        "_mad",
        "_state",
        "_arm_tick",
        "_peak_deg",
        "_peak_tick",
        "_due_tick",
        "_last_peak_tick",
        "_strides",
        "_stride_ticks",
    )

    def __init__(
        self,
        rate_hz: float = 100.0,
        *,
        cutoff_hz: float = 6.0,
        lead_fraction: float = 0.0,
        min_window_s: float = 0.05,
        min_drop_deg: float = 0.5,
        refractory_fraction: float = 0.5,
        min_stride_s: float = 0.7,
        max_stride_s: float = 3.0,
        initial_stride_s: float = 1.1,
        level_tau_strides: float = 1.5,
        arm_fraction: float = 0.2,
        min_excursion_deg: float = 6.0,
        max_gap_s: float = 0.5,
        max_abs_deg: float = 180.0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if not 0 < cutoff_hz < rate_hz / 2:
            raise ValueError(f"cutoff_hz must be in (0, {rate_hz / 2}), got {cutoff_hz}")
        if not 0 < min_stride_s <= initial_stride_s <= max_stride_s:
            raise ValueError(
                "need 0 < min_stride_s <= initial_stride_s <= max_stride_s, got "
                f"{min_stride_s}, {initial_stride_s}, {max_stride_s}"
            )
        if not 0 <= lead_fraction < refractory_fraction < 1:
            raise ValueError(
                "need 0 <= lead_fraction < refractory_fraction < 1 (a heel strike must be "
                f"declared before the next peak may count), got {lead_fraction}, "
                f"{refractory_fraction}"
            )
        if min(level_tau_strides, max_gap_s) <= 0 or min(min_window_s, min_drop_deg) < 0:
            raise ValueError(
                "level_tau_strides and max_gap_s must be positive, "
                "min_window_s and min_drop_deg non-negative"
            )
        self.rate_hz = float(rate_hz)
        self.lead_fraction = float(lead_fraction)
        self.refractory_fraction = float(refractory_fraction)
        self.min_stride_s = float(min_stride_s)
        self.max_stride_s = float(max_stride_s)
        self.initial_stride_s = float(initial_stride_s)
        self.arm_fraction = float(arm_fraction)
        self.min_drop_deg = float(min_drop_deg)
        self.min_excursion_deg = float(min_excursion_deg)
        self.max_abs_deg = float(max_abs_deg)
        self._b0, self._b1, self._b2, self._a1, self._a2 = _butter2_lowpass(cutoff_hz, rate_hz)
        self._delay_ticks = _dc_group_delay_samples(
            (self._b0, self._b1, self._b2), (1.0, self._a1, self._a2)
        )
        self.level_tau_strides = float(level_tau_strides)
        self._min_window_ticks = max(1, round(min_window_s * rate_hz))
        self._max_gap_ticks = max_gap_s * rate_hz
        self._min_stride_ticks = min_stride_s * rate_hz
        self._max_stride_ticks = max_stride_s * rate_hz
        # A swing rises from the arming level to its peak in well under half a stride;
        # the bound is the longest stride, not the estimate, so a slow walker's first
        # swings are never cut short by the initial guess.
        self._max_rise_ticks = 0.5 * self._max_stride_ticks
        self._tick = -1
        self._strides: list[float] = [0.0, 0.0, 0.0]
        self.reset()

    def reset(self) -> None:
        """Forget everything, as if just constructed (tick count included)."""
        self._tick = -1
        self._restart()

    @property
    def stride_s(self) -> float:
        """Current stride-time estimate (median of the last three valid intervals)."""
        return self._stride_ticks / self.rate_hz

    @property
    def group_delay_s(self) -> float:
        """Delay of the smoothing filter (the peak times behind the stride estimate and
        the optional lead are corrected for it)."""
        return self._delay_ticks / self.rate_hz

    def _restart(self) -> None:
        # Everything but the tick count: used by reset() and after a long data gap.
        self._last_finite_tick = -1
        self._n_finite = 0
        self._z1 = 0.0
        self._z2 = 0.0
        self._mean = 0.0
        self._mad = 0.0
        self._state = _WAIT_LOW
        self._arm_tick = -1
        self._peak_deg = -math.inf
        self._peak_tick = -1
        self._due_tick = -1
        self._last_peak_tick = -math.inf
        self._strides[0] = self._strides[1] = self._strides[2] = 0.0
        self._stride_ticks = self.initial_stride_s * self.rate_hz
        self._level_alpha = 1.0 / (self.level_tau_strides * self._stride_ticks)

    def push(self, hip_deg: float) -> bool:
        """Feed one sample (degrees, flexion positive); True if this tick is a heel strike."""
        self._tick += 1
        tick = self._tick
        x = float(hip_deg)
        # Non-finite or impossible angles are missing data: no state changes, no event
        # (NaN fails every comparison, so it lands here too).
        if not (-self.max_abs_deg <= x <= self.max_abs_deg):
            return False
        if self._last_finite_tick >= 0 and tick - self._last_finite_tick > self._max_gap_ticks:
            self._restart()
        self._last_finite_tick = tick

        # 1. Smoothing (biquad, transposed direct form II). Seeding the state with the
        # first sample's steady state avoids a start-up transient from 0 deg.
        if self._n_finite == 0:
            self._z1 = x * (1.0 - self._b0)
            self._z2 = x * (self._b2 - self._a2)
            self._mean = x
        y = self._b0 * x + self._z1
        self._z1 = self._b1 * x - self._a1 * y + self._z2
        self._z2 = self._b2 * x - self._a2 * y

        # 2. Adaptive level and excursion. A running average until the exponential
        # window is full, so the estimates are usable within the first stride.
        self._n_finite += 1
        alpha = max(self._level_alpha, 1.0 / self._n_finite)
        self._mean += alpha * (y - self._mean)
        self._mad += alpha * (abs(y - self._mean) - self._mad)
        excursion = math.pi * self._mad
        mean = self._mean

        # 3. One peak per stride.
        if excursion < self.min_excursion_deg:
            # Not walking (or not yet known to be): disarm, never fire.
            self._state = _WAIT_LOW
            return False
        state = self._state
        if state == _WAIT_LOW:
            if y < mean:
                self._state = _LOW
            return False
        if state == _LOW:
            if y > mean + self.arm_fraction * excursion:
                self._state = _TRACK
                self._arm_tick = tick
                self._new_max(y, tick)
            return False
        if y > self._peak_deg:
            self._new_max(y, tick)
            if tick - self._arm_tick > self._max_rise_ticks:
                # Still rising long after arming: not a swing (e.g. sitting down).
                self._state = _WAIT_LOW
            return False
        # The maximum stands once nothing higher came for the minimum window (or until
        # the optional lead is over) and the angle has left it; confirmation and
        # declaration coincide, so nothing is ever scheduled ahead.
        if tick >= self._due_tick and y < self._peak_deg - self.min_drop_deg:
            self._state = _WAIT_LOW
            return self._confirm_peak()
        return False

    def _new_max(self, y: float, tick: int) -> None:
        self._peak_deg = y
        self._peak_tick = tick
        # 5. Heel strike follows the (unsmoothed) maximum by lead_fraction of the stride.
        due = math.ceil(tick - self._delay_ticks + self.lead_fraction * self._stride_ticks - 0.5)
        self._due_tick = max(due, tick + self._min_window_ticks)

    def _confirm_peak(self) -> bool:
        """The maximum is confirmed now; True if it counts as this stride's heel strike."""
        peak = self._peak_tick - self._delay_ticks  # time of the unsmoothed maximum
        interval = peak - self._last_peak_tick
        # 4. Refractory period: too soon after the last peak to be a new stride.
        if interval < self.refractory_fraction * self._stride_ticks:
            return False
        if interval < math.inf:
            # Intervals outside the walking bounds (a pause, a missed stride) are clamped
            # rather than dropped, so the estimate still moves towards an unusually slow
            # or fast walker; the median of the last three keeps one outlier from
            # moving it at all.
            interval = min(max(interval, self._min_stride_ticks), self._max_stride_ticks)
            s = self._strides
            s[0], s[1], s[2] = s[1], s[2], interval
            if s[0] > 0.0:
                self._stride_ticks = max(min(s[0], s[1]), min(max(s[0], s[1]), s[2]))
            elif s[1] > 0.0:
                self._stride_ticks = 0.5 * (s[1] + s[2])
            else:
                self._stride_ticks = s[2]
            self._level_alpha = 1.0 / (self.level_tau_strides * self._stride_ticks)
        self._last_peak_tick = peak
        return True


def detect_heel_strikes(
    hip_deg: NDArray[np.floating], rate_hz: float = 100.0, **options: float
) -> IntArray:
    """Sample indices at which the streaming detector declares a heel strike.

    ``hip_deg`` is one side's hip angle, shape (N,); ``options`` go to
    :class:`KinematicHeelStrikeDetector`. The samples are pushed one by one through a
    fresh detector, so the result is exactly what the controller would declare live
    (causal, with its latency).
    """
    x = np.asarray(hip_deg, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"hip_deg must have shape (N,), got {x.shape}")
    det = KinematicHeelStrikeDetector(rate_hz, **options)
    push = det.push
    out = [i for i, v in enumerate(x.tolist()) if push(v)]
    return np.asarray(out, dtype=np.int64)


class TimingError(TypedDict):
    """Timing of detected against true heel strikes (detected - true; negative = early)."""

    mean_ms: float
    sd_ms: float
    mean_abs_ms: float
    matched: int
    missed: int
    false_positives: int
    n_true: int
    n_detected: int


def timing_error(
    detected: NDArray[np.integer],
    truth: NDArray[np.integer],
    rate_hz: float = 100.0,
    max_match_s: float = 0.3,
) -> TimingError:
    """Pair each true heel strike with the nearest detection within ``max_match_s``.

    Pairing is one-to-one (closest pairs first), so one detection can never serve two
    true heel strikes. Unpaired true heel strikes are ``missed``, unpaired detections
    ``false_positives``. ``mean_ms``/``sd_ms`` (sample SD) are over the matched pairs,
    NaN when there are none (SD needs two).
    """
    det = np.sort(np.asarray(detected, dtype=np.int64).ravel())
    tru = np.sort(np.asarray(truth, dtype=np.int64).ravel())
    window = max_match_s * rate_hz
    pairs: list[tuple[int, int, int]] = []  # (|error|, truth index, detection index)
    if len(det):
        lo = np.searchsorted(det, tru - window, side="left")
        hi = np.searchsorted(det, tru + window, side="right")
        for i, (a, b) in enumerate(zip(lo.tolist(), hi.tolist(), strict=True)):
            for j in range(a, b):
                pairs.append((abs(int(det[j] - tru[i])), i, j))
    pairs.sort()
    used_t: set[int] = set()
    used_d: set[int] = set()
    errors: list[int] = []
    for _, i, j in pairs:
        if i in used_t or j in used_d:
            continue
        used_t.add(i)
        used_d.add(j)
        errors.append(int(det[j] - tru[i]))
    err_ms = np.asarray(errors, dtype=np.float64) * (1000.0 / rate_hz)
    n = len(err_ms)
    return TimingError(
        mean_ms=float(err_ms.mean()) if n else math.nan,
        sd_ms=float(err_ms.std(ddof=1)) if n > 1 else math.nan,
        mean_abs_ms=float(np.abs(err_ms).mean()) if n else math.nan,
        matched=n,
        missed=len(tru) - n,
        false_positives=len(det) - n,
        n_true=len(tru),
        n_detected=len(det),
    )


# --- Non-causal label timing, the able-bodied offset correction, a footswitch ----------
#: Where ``hipexo`` keeps the fitted MFA-to-heel-contact correction.
HEEL_STRIKE_OFFSET_FILE = "heel_strike_offset.json"


def _biquad(
    coeffs: tuple[float, float, float, float, float], x: list[float], z1: float, z2: float
) -> list[float]:
    """``x`` through the biquad (b0, b1, b2, a1, a2), transposed direct form II from the
    state (z1, z2), as ``scipy.signal.lfilter`` computes it."""
    b0, b1, b2, a1, a2 = coeffs
    out = []
    for xi in x:
        yi = b0 * xi + z1
        z1 = b1 * xi - a1 * yi + z2
        z2 = b2 * xi - a2 * yi
        out.append(yi)
    return out


def filtfilt2(
    coeffs: tuple[float, float, float, float, float], x: NDArray[np.float64], padlen: int
) -> NDArray[np.float64]:
    """``scipy.signal.filtfilt(b, a, x, padlen=padlen)`` for a biquad, in plain Python and
    NumPy (the controller process loads no SciPy; the tests compare the two): the signal
    extended by its odd reflection at both ends, filtered forward from the filter's
    steady state at the first value (``lfilter_zi``), then backward from the steady
    state at the last output, the extension cut off again (Gustafsson's start-up is
    not used: SciPy's default ``method="pad"``)."""
    b0, b1, b2, a1, a2 = coeffs
    x = np.asarray(x, dtype=np.float64)
    n = int(padlen)
    if n >= len(x):
        raise ValueError(f"padlen ({n}) must be less than the signal's length ({len(x)})")
    if n > 0:
        ext = np.concatenate([2.0 * x[0] - x[n:0:-1], x, 2.0 * x[-1] - x[-2 : -(n + 2) : -1]])
    else:
        ext = x
    # lfilter_zi: the state of a filter at rest with unit input, (I - A^T) zi = b[1:] - a[1:] b0.
    zi = np.linalg.solve(np.array([[1.0 + a1, -1.0], [a2, 1.0]]), [b1 - a1 * b0, b2 - a2 * b0])
    fwd = _biquad(coeffs, ext.tolist(), float(zi[0] * ext[0]), float(zi[1] * ext[0]))
    y0 = fwd[-1]
    back = _biquad(coeffs, fwd[::-1], float(zi[0] * y0), float(zi[1] * y0))
    y = np.asarray(back[::-1], dtype=np.float64)
    return y[n:-n] if n > 0 else y


def _zero_phase_lowpass(
    x: NDArray[np.float64], cutoff_hz: float, rate_hz: float
) -> NDArray[np.float64]:
    """The detector's 6 Hz Butterworth run forward and backward: no delay at all."""
    pad = min(len(x) - 1, 3 * 3)
    return filtfilt2(_butter2_lowpass(cutoff_hz, rate_hz), x, pad)


#: Samples after the contralateral search window that the zero-phase smoothing needs
#: before the extension maximum in it is taken as found (50 ms, the detector's own
#: confirmation window): the label then waits for them (``ready``).
CONTRA_EDGE_S = 0.05


#: Samples before the contralateral search window the zero-phase smoothing starts from
#: (0.6 s, the flexion maximum's search window): enough for the filter to settle, and
#: inside the history the loop holds for an update's first label.
CONTRA_PREFIX_S = 0.6


def _contra_extension_max(
    contra: NDArray[np.float64], center: int, half: int, rate_hz: float, cutoff_hz: float
) -> int | None:
    """The contralateral hip's extension maximum (the minimum of its zero-phase smoothed
    angle) within ``center +- half``, or None when the minimum lies on the window's edge
    (no extremum there: the contralateral gait does not keep the able-bodied timing) or
    the samples are missing. Uses ``contra`` up to ``center + half + CONTRA_EDGE_S`` only.
    """
    lo, hi = center - half, center + half
    edge = max(1, round(CONTRA_EDGE_S * rate_hz))
    a = max(0, lo - round(CONTRA_PREFIX_S * rate_hz))
    b = hi + edge + 1
    if lo < 1 or b > len(contra):
        return None
    seg = contra[a:b]
    if len(seg) < 12 or not np.all(np.isfinite(seg)):
        return None
    smooth = _zero_phase_lowpass(seg, cutoff_hz, rate_hz)
    k = int(np.argmin(smooth[lo - a : hi - a + 1]))
    if k == 0 or k == 2 * half:
        return None
    return lo + k


def _contra_ready(
    label: int, stride: float, contra_offset: float, agree: float, rate: float
) -> int:
    center = label - round(contra_offset * stride)
    half = max(1, round(agree * stride))
    return center + half + max(1, round(CONTRA_EDGE_S * rate))


def _check_refine_input(
    x: NDArray[np.float64],
    det: NDArray[np.int64],
    offset_fraction: float,
    contra_deg: NDArray[np.floating] | None,
    contra_offset_fraction: float | None,
    agree_fraction: float,
) -> NDArray[np.float64] | None:
    """:func:`refine_heel_strikes`' arguments checked; the contralateral samples or None."""
    if x.ndim != 1:
        raise ValueError(f"hip_deg must have shape (N,), got {x.shape}")
    if not -0.5 < offset_fraction < 0.5:
        raise ValueError(f"offset_fraction must be in (-0.5, 0.5), got {offset_fraction}")
    if len(det) and (det.min() < 0 or det.max() >= len(x)):
        raise ValueError("detections must index into hip_deg")
    if contra_deg is None:
        return None
    contra = np.asarray(contra_deg, dtype=np.float64)
    if contra.shape != x.shape:
        raise ValueError(f"contra_deg must have the shape of hip_deg {x.shape}, got {contra.shape}")
    if contra_offset_fraction is None or not -0.5 < contra_offset_fraction < 0.5:
        raise ValueError(
            f"contra_deg needs contra_offset_fraction in (-0.5, 0.5), got {contra_offset_fraction}"
        )
    if not 0.0 < agree_fraction < 0.5:
        raise ValueError(f"agree_fraction must be in (0, 0.5), got {agree_fraction}")
    return contra


def refine_heel_strikes(
    hip_deg: NDArray[np.floating],
    detections: NDArray[np.integer],
    rate_hz: float = 100.0,
    offset_fraction: float = 0.0,
    window_s: float = 0.6,
    cutoff_hz: float = 6.0,
    *,
    contra_deg: NDArray[np.floating] | None = None,
    contra_offset_fraction: float | None = None,
    agree_fraction: float = 0.0,
) -> tuple[IntArray, IntArray]:
    """Label times for causally detected heel strikes, refined over the past window.

    Labels are backward: the two cycles of an update are labelled only once the third
    heel strike has been declared, so their heel-strike times may use the samples
    around each event, not only those before it. For each causal detection ``d``
    (:func:`detect_heel_strikes`) the flexion maximum is re-located on the zero-phase
    smoothed angle within ``window_s`` before ``d`` (using samples up to ``d`` only),
    removing the detector's confirmation delay and filter lag. The heel strike follows
    the maximum by ``offset_fraction`` of the stride (the terminal-swing interval,
    fitted on able-bodied data by :func:`fit_heel_strike_offset`), the stride taken as
    the median of the last three refined maximum-to-maximum intervals, so only the
    past is used.

    **Contralateral fusion** (``contra_deg``, the other hip's angle on the same samples,
    with ``contra_offset_fraction`` and ``agree_fraction`` from
    :func:`fit_contralateral_offset`). In walking the trailing hip reaches its peak
    extension at the end of terminal stance, at the other foot's initial contact
    (Perry & Burnfield, "Gait Analysis: Normal and Pathological Function", 2nd ed.,
    2010, ch. 2 and 8: peak extension at ~50 % of the cycle, contralateral initial
    contact at 50 %), so the contralateral extension maximum is a second, independent
    marker of this side's heel strike, and one from the other encoder: its error does
    not share the flexion maximum's dependence on this side's swing shape. Its
    interval to the heel strike (``contra_offset_fraction`` of the stride, a few %
    after it) is fitted on the able-bodied training data like the flexion maximum's.
    The label is the mean of the two estimates when the contralateral extremum lies
    within ``agree_fraction`` of the stride of where the flexion maximum puts it
    (three robust SDs of the able-bodied disagreement); otherwise the flexion-maximum
    estimate alone. The gate matters: the interval between the two sides' events is a
    property of the gait, not of the encoders, and in asymmetric (hemiparetic) gait it
    is not the able-bodied one (step-time asymmetry, Patterson et al. 2008, Arch Phys
    Med Rehabil 89:304-310), so an able-bodied contralateral interval is used only
    where the patient's gait shows it. Using it needs the contralateral samples up to
    ``CONTRA_EDGE_S`` after the search window: ``ready`` then includes them.

    Returns ``(labels, ready)``: the refined label sample of each detection and the
    first sample at which it is known (at least ``max(d, label)``; with a positive
    offset or the contralateral search a label can need samples after its
    confirmation, and the update then waits for them). Each label uses samples up to
    its ``ready`` only, so a call with the samples up to ``ready.max()`` gives the same
    labels as one with the whole recording (a label whose contralateral samples are
    not there yet falls back to the flexion maximum: call again once they are). Both
    have the length of ``detections``; the trigger stays causal.
    """
    x = np.asarray(hip_deg, dtype=np.float64)
    det = np.asarray(detections, dtype=np.int64)
    contra = _check_refine_input(
        x, det, offset_fraction, contra_deg, contra_offset_fraction, agree_fraction
    )
    win = max(2, round(window_s * rate_hz))
    peaks = np.empty(len(det), dtype=np.int64)
    for k, d in enumerate(det.tolist()):
        a = max(0, d - 3 * win)
        seg = x[a : d + 1]
        if len(seg) < 12 or not np.all(np.isfinite(seg)):
            peaks[k] = d
            continue
        smooth = _zero_phase_lowpass(seg, cutoff_hz, rate_hz)
        lo = max(0, len(seg) - win)
        peaks[k] = a + lo + int(np.argmax(smooth[lo:]))
    labels = peaks.copy()
    strides = np.zeros(len(det))
    if len(det) > 1:
        intervals = np.diff(peaks).astype(np.float64)
        strides[0] = float(intervals[0])
        for k in range(1, len(det)):
            strides[k] = float(np.median(intervals[max(0, k - 3) : k]))
        if offset_fraction != 0.0:
            labels = peaks + np.round(offset_fraction * strides).astype(np.int64)
    labels = np.clip(labels, 0, len(x) - 1)
    ready = np.maximum(det, labels)
    if contra is not None and contra_offset_fraction is not None:
        fusion = ContraFusion(contra_offset_fraction, agree_fraction)
        _fuse_contralateral(labels, ready, strides, contra, fusion, rate_hz, cutoff_hz)
    return labels.astype(np.int64), ready.astype(np.int64)


def _fuse_contralateral(
    labels: NDArray[np.int64],
    ready: NDArray[np.int64],
    strides: NDArray[np.float64],
    contra: NDArray[np.float64],
    fusion: ContraFusion,
    rate_hz: float,
    cutoff_hz: float,
) -> None:
    """:func:`refine_heel_strikes`' contralateral fusion, in place: each label the mean
    of its flexion-maximum estimate and the other hip's extension maximum where they
    agree; its ``ready`` no earlier than the contralateral samples it needs."""
    off, agree = fusion.contra_offset_fraction, fusion.agree_fraction
    for k in range(len(labels)):
        stride = float(strides[k])
        if not stride > 0:
            continue
        own = int(labels[k])
        ready[k] = max(int(ready[k]), _contra_ready(own, stride, off, agree, rate_hz))
        center = own - round(off * stride)
        half = max(1, round(agree * stride))
        ext = _contra_extension_max(contra, center, half, rate_hz, cutoff_hz)
        if ext is not None:
            other = ext + off * stride
            labels[k] = min(max(round(0.5 * (own + other)), 0), len(contra) - 1)


def fit_contralateral_offset(
    recordings: Sequence[tuple[NDArray[Any], NDArray[Any], NDArray[Any]]],
    offset_fraction: float,
    rate_hz: float = 100.0,
) -> dict[str, float]:
    """The contralateral extension maximum's interval to this side's heel strike.

    ``recordings`` are (this side's hip angle, the other side's, this side's reference
    heel strikes) of the able-bodied *training* population, never an evaluated trial.
    For each refined flexion-maximum label (``offset_fraction``, from
    :func:`fit_heel_strike_offset`) the contralateral extension maximum is searched
    within 45 % of a stride of it (the one extension maximum of the other hip in the
    stride, wherever the gait puts it), as :func:`refine_heel_strikes` then does with the fitted
    values. Returns ``contra_offset_fraction``: the median (true heel strike -
    contralateral extension maximum) / stride (negative: the maximum comes after
    contact); ``agree_fraction``: three robust SDs (MAD x 1.4826) of the disagreement
    between the two estimates, the gate :func:`refine_heel_strikes` fuses within; its
    spread and the count.
    """
    fracs: list[float] = []
    disagree: list[float] = []
    for hip, contra, truth in recordings:
        x = np.asarray(hip, dtype=np.float64)
        c = np.asarray(contra, dtype=np.float64)
        det = detect_heel_strikes(x, rate_hz)
        labels, _ = refine_heel_strikes(x, det, rate_hz, offset_fraction)
        tru = np.sort(np.asarray(truth, dtype=np.int64))
        if len(tru) < 3 or len(labels) < 2:
            continue
        for own, stride in zip(labels.tolist(), np.diff(labels).tolist(), strict=False):
            if stride <= 0:
                continue
            ext = _contra_extension_max(c, own, max(1, round(0.45 * stride)), rate_hz, 6.0)
            j = int(np.argmin(np.abs(tru - own)))
            if ext is None or not 0 < j < len(tru):
                continue
            true_stride = float(tru[j] - tru[j - 1])
            fracs.append((tru[j] - ext) / true_stride)
            disagree.append((ext - own) / true_stride)
    if not fracs:
        raise ValueError("no contralateral extension maximum could be paired with a heel strike")
    arr = np.asarray(fracs)
    med = float(np.median(arr))
    dis = np.asarray(disagree) + med  # (contralateral estimate - own estimate) / stride
    spread = float(1.4826 * np.median(np.abs(dis - np.median(dis))))
    return {
        "contra_offset_fraction": med,
        "contra_spread_fraction": float(1.4826 * np.median(np.abs(arr - med))),
        "agree_fraction": 3.0 * spread,
        "contra_n": float(len(arr)),
    }


def fit_heel_strike_offset(
    recordings: Sequence[tuple[NDArray[Any], NDArray[Any]]],
    rate_hz: float = 100.0,
) -> dict[str, float]:
    """Median interval from the refined flexion maximum to the reference heel contact.

    ``recordings`` are (one side's hip angle, its reference heel strikes) pairs: of
    the able-bodied *training* population against the force plate (the population
    correction), or of one patient's side against a footswitch on a short
    first-visit walk (the per-patient calibration); never an evaluated trial. The interval
    is in fractions of the stride (terminal swing: ~10-15 % of the cycle in normal
    gait, Perry & Burnfield 2010, ch. 2); the median is robust to the odd missed
    detection. Returns the fraction, its spread (MAD x 1.4826) and the count.
    """
    fracs: list[float] = []
    for hip, truth in recordings:
        det = detect_heel_strikes(np.asarray(hip, dtype=np.float64), rate_hz)
        peaks, _ = refine_heel_strikes(hip, det, rate_hz, 0.0)
        tru = np.sort(np.asarray(truth, dtype=np.int64))
        if len(tru) < 2:
            continue
        for p in peaks.tolist():
            j = int(np.searchsorted(tru, p))  # first true strike at or after the maximum
            if 0 < j < len(tru):
                stride = float(tru[j] - tru[j - 1])
                f = (tru[j] - p) / stride
                if 0.0 <= f < 0.4:
                    fracs.append(f)
    if not fracs:
        raise ValueError("no detection could be paired with a true heel strike")
    arr = np.asarray(fracs)
    med = float(np.median(arr))
    return {
        "offset_fraction": med,
        "spread_fraction": float(1.4826 * np.median(np.abs(arr - med))),
        "n": float(len(arr)),
    }


def task_key(task: str, speed_mps: float, incline_deg: float) -> str:
    """The key a per-task calibration is stored and found under (task, speed, incline):
    the flexion-maximum-to-contact interval changes with all three."""
    return f"{task} {speed_mps:.2f} m/s {abs(incline_deg):.1f} deg"


def calibrate_from_recording(path: str | Path) -> tuple[tuple[float, float], int]:
    """A per-side calibration from a finished trial's recording (MCAP): its hip angles
    (``/hip/angles``) against its footswitch heel strikes (``/gait/events``), each
    event placed on the hip sample logged nearest to it. Returns
    ((left, right) offset fraction, heel strikes used)."""
    from controller.recording.recorder import read_recording

    topics = read_recording(path)
    hips = topics.get("/hip/angles", [])
    if len(hips) < 500:
        raise ValueError("the recording holds under 5 s of hip angles; walk longer")
    t = np.array([ns for ns, _ in hips], dtype=np.int64)
    angles = np.array([[p["left_deg"], p["right_deg"]] for _, p in hips], dtype=np.float64)
    offsets: list[float] = []
    used = 0
    for side, name in enumerate(("left", "right")):
        ev = [
            ns
            for ns, p in topics.get("/gait/events", [])
            if p.get("side") == name and p.get("kind") == "heel_strike"
        ]
        if len(ev) < 5:
            raise ValueError(f"the recording holds {len(ev)} {name} heel strikes; 5 are needed")
        idx = np.clip(np.searchsorted(t, np.asarray(ev, dtype=np.int64)), 0, len(t) - 1)
        fit = fit_heel_strike_offset([(angles[:, side], np.unique(idx))])
        offsets.append(fit["offset_fraction"])
        used += int(fit["n"])
    return (offsets[0], offsets[1]), used


def load_heel_strike_offset(path: str | Path) -> float:
    """The fitted ``offset_fraction`` from a JSON written by the training step."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(
            f"heel-strike offset correction not found: {p} (fit it with "
            "controller.research.training.write_heel_strike_offset)"
        )
    try:
        value = float(json.loads(p.read_text())["offset_fraction"])
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{p}: expected a JSON object with a numeric offset_fraction") from exc
    if not -0.5 < value < 0.5:
        raise ValueError(f"{p}: offset_fraction must be in (-0.5, 0.5), got {value}")
    return value


class ContraFusion(NamedTuple):
    """Contralateral fusion of the kinematic labels (:func:`refine_heel_strikes`): the
    contralateral extension maximum's interval to heel contact and the agreement gate,
    both fractions of the stride, fitted on able-bodied training data
    (:func:`fit_contralateral_offset`)."""

    contra_offset_fraction: float
    agree_fraction: float


def load_contra_fusion(path: str | Path) -> ContraFusion | None:
    """The contralateral fusion written beside the offset by the training step
    (``contra_offset_fraction``, ``agree_fraction`` in ``heel_strike_offset.json``), or
    None when the file holds none (labels then come from the flexion maximum alone)."""
    p = Path(path)
    if not p.exists():
        return None
    data = json.loads(p.read_text())
    if "contra_offset_fraction" not in data and "agree_fraction" not in data:
        return None
    try:
        fusion = ContraFusion(float(data["contra_offset_fraction"]), float(data["agree_fraction"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(
            f"{p}: contralateral fusion needs numeric contra_offset_fraction and agree_fraction"
        ) from exc
    if not (-0.5 < fusion.contra_offset_fraction < 0.5 and 0.0 < fusion.agree_fraction < 0.5):
        raise ValueError(
            f"{p}: contra_offset_fraction must be in (-0.5, 0.5) and agree_fraction in "
            f"(0, 0.5), got {fusion.contra_offset_fraction}, {fusion.agree_fraction}"
        )
    return fusion


class FootswitchModel:
    """A heel switch (FSR insole) per foot: true heel contact plus a timing error.

    The one footswitch of the project: the simulated device's switch frames
    (:func:`controller.sim.device.footswitch_events`) and the offline evaluation's
    footswitch labels and calibration walks are drawn here, so the runtime and the
    evaluation see the same sensor.

    Published accuracy: pressure-insole contact detection against an instrumented
    treadmill reaches 1-5 ms mean absolute error with the best algorithm (Blades et
    al. 2023, Sensors 23:2736, on -6..+6 deg grades, against a 40 N force
    threshold); footswitches against a force plate, 2.4 +- 2.1 ms in able-bodied
    walkers (Hanlon & Anderson 2009, Gait Posture 30:523-527). A single heel FSR fires on
    heel loading, not first contact, and in hemiparetic gait the heel often lands late
    or flat-footed. We therefore take a conservative model: a late bias of ``bias_ms``
    (15 ms) on every event, a per-donning bias of sd ``donning_sd_ms`` (10 ms: the
    placement of the sensor under the heel stays for the donning, so its error is
    shared by every event of it), white jitter of sd ``jitter_sd_ms`` (10 ms), and the
    100 Hz sampling of the bus (events fall on ticks). The error is not clipped: a
    force plate's 40 N threshold also lags first contact, and Blades et al. report
    signed errors either way. Constructor arguments; deterministic from ``seed``.
    """

    def __init__(
        self,
        bias_ms: float = 15.0,
        jitter_sd_ms: float = 10.0,
        donning_sd_ms: float = 10.0,
        rate_hz: float = 100.0,
    ) -> None:
        values = (bias_ms, jitter_sd_ms, donning_sd_ms, rate_hz)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"footswitch settings must be finite, got {values}")
        if min(jitter_sd_ms, donning_sd_ms) < 0 or not rate_hz > 0:
            raise ValueError("jitter_sd_ms and donning_sd_ms must be >= 0 and rate_hz > 0")
        if abs(bias_ms) > 200:
            raise ValueError(f"bias_ms must be within +-200 ms, got {bias_ms}")
        self.bias_ms = float(bias_ms)
        self.jitter_sd_ms = float(jitter_sd_ms)
        self.donning_sd_ms = float(donning_sd_ms)
        self.rate_hz = float(rate_hz)

    def events(self, truth: NDArray[np.integer], n: int, seed: int) -> IntArray:
        """Switch events (sample indices, sorted, unique, inside [0, n)) for true strikes."""
        rng = np.random.default_rng([seed, 0xF5])
        return self._place(truth, self._donning_bias_ms(rng), rng, n)

    def contacts(
        self,
        strikes: NDArray[np.integer],
        heel_offs: NDArray[np.floating],
        n: int,
        seed: int,
        foot: int,
    ) -> tuple[IntArray, IntArray]:
        """One foot's switch closing (contact on, from the true heel strikes) and
        opening (contact off, from heel rise), sample indices inside [0, n): one donning,
        so one bias for both. The opening's timing error is taken as the closing's (an
        assumption: the studies timed initial contact only)."""
        rng = np.random.default_rng([seed, 0xF5, 1 + foot])
        bias = self._donning_bias_ms(rng)
        return self._place(strikes, bias, rng, n), self._place(heel_offs, bias, rng, n)

    def _donning_bias_ms(self, rng: np.random.Generator) -> float:
        return self.bias_ms + self.donning_sd_ms * float(rng.standard_normal())

    def _place(
        self, times: NDArray[Any], bias_ms: float, rng: np.random.Generator, n: int
    ) -> IntArray:
        """Each time on its nearest sample, plus the bias and its own jitter in samples."""
        t = np.rint(np.asarray(times, dtype=np.float64)).astype(np.int64)
        err_ms = bias_ms + self.jitter_sd_ms * rng.standard_normal(len(t))
        ev = t + np.round(err_ms * self.rate_hz / 1000.0).astype(np.int64)
        return np.unique(ev[(ev >= 0) & (ev < n)]).astype(np.int64)
