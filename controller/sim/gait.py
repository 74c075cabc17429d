"""Seeded, deterministic simulator of bilateral hip flexion with true gait phase.

Without hardware, this module *is* the patient: it produces the 100 Hz hip encoder
streams, the true (backward-labelled) gait phase of each side and the heel strikes a
force-plate treadmill would report. The real-time runtime, the offline evaluation and
the baseline training all draw from it.

How a trajectory is built (one side, one sample):

1. **Timing.** Heel strikes of the reference (left) side come from a stride-time
   model; the right side strikes at a fraction of the left cycle (0.5 able-bodied,
   0.75 emulated hemiplegia). Phase is linear 0 -> 1 between a side's heel strikes,
   exactly the backward label the force plate gives. Heel strikes fall on samples,
   so phase is 0 on the heel-strike sample.
2. **Stance/swing warp.** The normative curve has toe-off at ``TEMPLATE_TOE_OFF`` of
   the cycle; a side with a different stance fraction is warped piecewise-linearly so
   its own toe-off lands there.
3. **Shape.** :mod:`controller.sim.normative` gives the Schwartz (2008) mean at the
   current speed; each subject perturbs it (amplitude, offset, harmonic shape, timing)
   and each stride jitters amplitude and offset.
4. **Task.** Ramp ascent/descent add an incline-dependent offset that is largest
   around initial contact (see :func:`incline_delta_deg`).
5. **Impairment.** For the emulated hemiplegic population the impaired (right) side
   has a stiff-knee pattern (see :func:`impairment_delta_deg`).
6. **Sensor.** A device-fit offset per side (constant for a visit), soft-tissue /
   strap artefact as low-pass noise, and white encoder noise.
7. **Variability between trials and over time** (:class:`Variability`): a new
   donning offset per trial, a slow drift of posture within a trial, metronome
   asynchrony of the paced (hemiplegic) heel strikes, speed- and incline-dependent
   asymmetry of the impaired side, and a severity that differs between patients.
   These draw from their own random stream, so with :data:`NO_VARIABILITY` a
   recording is exactly what it was before they were added (used for ablations).

Modelling choices and their sources are given where each constant is defined. Nothing
here is tuned to make a later result look good; the constants come from the cited
literature, the paper's own description of its emulated gait, or the reference data.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from controller.core.events import TrialEvent
from controller.core.tasks import TASK_NAMES
from controller.sim import normative
from controller.sim.events import apply_events, speed_segments

Population = Literal["able-bodied", "hemiplegic"]
POPULATIONS: tuple[str, ...] = ("able-bodied", "hemiplegic")
TASKS: tuple[str, ...] = TASK_NAMES
RATE_HZ = 100.0
CSV_HEADER = (
    "time_s",
    "left_hip_deg",
    "right_hip_deg",
    "left_phase_pct",
    "right_phase_pct",
    "left_heel_strike",
    "right_heel_strike",
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Toe-off at ~60 % of the cycle in normal walking (Perry & Burnfield, "Gait Analysis",
#: 2nd ed., 2010, ch. 2). Used as the anchor of the stance/swing warp.
TEMPLATE_TOE_OFF = 0.60

#: Task speed ranges the simulator accepts (the speeds and inclines of the paper's training set).
SPEED_LIMITS_MPS = {"LG": (0.2, 1.4), "RA": (0.4, 1.0), "RD": (0.4, 1.0)}
INCLINE_LIMIT_DEG = 10.0

#: Emulated hemiplegia (paper, "Hemiplegic Gait Emulation"): metronome strides of 1.1 s
#: at the slow and 1.4 s at the nominal speed, in the paper's own order. The speeds are
#: not stated in the paper; 0.6 and 1.0 m/s lie inside its RA/RD range (0.4-1.0 m/s).
HEMI_SLOW_MPS = 0.6
HEMI_NOMINAL_MPS = 1.0
HEMI_STRIDE_S = (1.1, 1.4)
HEMI_STRIDE_LIMITS_S = (0.9, 1.8)
#: Impaired-side heel strike at 75 % of the unimpaired cycle (paper, metronome cue).
HEMI_CONTRA_HS_FRACTION = 0.75
#: Swing-time asymmetry ratio, impaired / unimpaired (paper: 1.74).
HEMI_SWING_RATIO = 1.74
#: Unimpaired-side stance fraction. With the impaired heel strike at 75 % the
#: unimpaired toe-off must come after it (double support); 3 % of the cycle is the
#: shortest double support seen in hemiparetic gait (Olney & Richards 1996, Gait
#: Posture 4:136-148, report long paretic pre-swing and short non-paretic pre-swing).
#: The impaired stance fraction then follows from the swing ratio (see _swing_fractions).
HEMI_UNIMPAIRED_STANCE = 0.78


@dataclass(frozen=True)
class Variability:
    """Sources of variability between trials, within a trial and between patients.

    Without them simulated patients were more stereotyped than people: the
    per-subject silhouette of the paper's six tasks in the gait manifold was
    0.46 +- 0.02 against the paper's 0.08 +- 0.09 on its subjects. Each field is one
    source; 0 / False switches it off (``[variability]`` in a protocol TOML).

    - ``redon_sd_deg``: sagittal offset of each thigh cuff, redrawn per trial (each
      :func:`simulate` call is one donning), sd 2 deg per side. Between-session
      errors of sagittal hip angles are 2-4 deg in the systematic review of
      McGinley et al. 2009 (Gait Posture 29:360-369), within-session errors
      smaller; 2 deg is the lower end, on top of the visit's fit offset.
    - ``posture_drift_sd_deg`` / ``posture_drift_tau_s``: a slow drift of the
      posture offset (pelvic tilt, common to both hips) within a trial, an
      Ornstein-Uhlenbeck process of stationary sd 1.5 deg and time constant 60 s.
      Treadmill kinematics keep changing for several minutes of walking (Matsas,
      Taylor & McBurney 2000, Gait Posture 11:46-53: ~6 min to familiarise; Wass,
      Taylor & Matsas 2005, Gait Posture 21:72-79, longer in older people); the
      amplitude is kept below the between-session error above.
    - ``pacing_async_sd`` / ``pacing_async_ar``: asynchrony of the metronome-paced
      impaired heel strike, as a fraction of the stride, sd 3 % (~40 ms at a 1.25 s
      stride) with lag-one autocorrelation 0.5. Paced footfalls are not fully
      synchronised with the beat (Dickstein & Plax 2012, Percept Mot Skills
      114:21-28; relative-phase variability of paced treadmill walking, Roerdink
      et al. 2007, Phys Ther 87:1009-1022, in stroke); a linear phase correction of
      gain ~0.5 per event (Repp 2005, Psychon Bull Rev 12:969-992) gives the
      autocorrelation. The previous model had 1 % white jitter.
    - ``speed_asymmetry``: the impaired side raises its hip excursion with speed
      less than the unimpaired side, the less so the more severe the patient
      (Jonkers, Delp & Patten 2009, Gait Posture 29:129-137: lower-functioning
      patients fail to raise paretic hip flexion power with speed).
    - ``incline_asymmetry``: the impaired side's incline adaptation of hip flexion
      is reduced (Zhang et al. 2022, Front Neurol 13:850682: paretic hip flexion
      peak rises with incline, but stays below controls').
    - ``severity``: one severity score per patient, z ~ N(0, 1), drives the
      extension deficit, excursion, speed and incline gains together instead of
      independently narrow draws: stroke gait spans distinct severity clusters
      (Mulroy et al. 2003, Gait Posture 18:114-125). The paper's timing of the
      emulated gait (75 % heel strike, swing ratio 1.74) is not touched.
    """

    redon_sd_deg: float = 2.0
    posture_drift_sd_deg: float = 1.5
    posture_drift_tau_s: float = 60.0
    pacing_async_sd: float = 0.03
    pacing_async_ar: float = 0.5
    speed_asymmetry: bool = True
    incline_asymmetry: bool = True
    severity: bool = True

    def __post_init__(self) -> None:
        for name in ("redon_sd_deg", "posture_drift_sd_deg", "pacing_async_sd"):
            v = getattr(self, name)
            if not 0.0 <= v <= 10.0:
                raise ValueError(f"variability {name} must be in [0, 10], got {v}")
        if not self.posture_drift_tau_s > 0:
            raise ValueError(
                f"posture_drift_tau_s must be positive, got {self.posture_drift_tau_s}"
            )
        if not 0.0 <= self.pacing_async_ar < 1.0:
            raise ValueError(f"pacing_async_ar must be in [0, 1), got {self.pacing_async_ar}")


DEFAULT_VARIABILITY = Variability()
#: Everything off: the simulator as it was before :class:`Variability`.
NO_VARIABILITY = Variability(0.0, 0.0, 60.0, 0.0, 0.0, False, False, False)


@dataclass(frozen=True)
class Segment:
    """A stretch of walking at one task; speed and incline may ramp within it."""

    task: str
    speed_mps: float
    duration_s: float
    incline_deg: float = 0.0
    end_speed_mps: float | None = None
    end_incline_deg: float | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(TASKS)}, got {self.task!r}")
        lo, hi = SPEED_LIMITS_MPS[self.task]
        for v in (self.speed_mps, self.end_speed_mps):
            if v is not None and not lo <= v <= hi:
                raise ValueError(f"speed for {self.task} must be {lo}-{hi} m/s, got {v}")
        for inc in (self.incline_deg, self.end_incline_deg):
            if inc is None:
                continue
            if self.task == "LG" and inc != 0.0:
                raise ValueError("level ground (LG) takes incline 0")
            if self.task != "LG" and not 0.0 < inc <= INCLINE_LIMIT_DEG:
                raise ValueError(
                    f"{self.task} incline must be in (0, {INCLINE_LIMIT_DEG}] degrees "
                    f"(a magnitude; the task gives the sign), got {inc}"
                )
        if not self.duration_s > 0:
            raise ValueError(f"duration must be positive, got {self.duration_s}")

    @property
    def signed_incline_deg(self) -> tuple[float, float]:
        sign = {"LG": 0.0, "RA": 1.0, "RD": -1.0}[self.task]
        end = self.end_incline_deg if self.end_incline_deg is not None else self.incline_deg
        return sign * self.incline_deg, sign * end


@dataclass(frozen=True)
class SideParams:
    amplitude: float
    offset_deg: float
    fit_offset_deg: float
    shape_coef: tuple[float, ...]
    stance_fraction: float


@dataclass(frozen=True)
class Subject:
    """One simulated person: everything that stays the same between their trials."""

    population: str
    seed: int
    left: SideParams
    right: SideParams
    timing_shift: float
    cadence_factor: float
    contra_hs_fraction: float
    stride_cv: float
    impaired_rom_scale: float = 1.0
    extension_deficit_deg: float = 0.0
    #: Severity z-score (0 = the typical emulated patient); see :class:`Variability`.
    severity: float = 0.0
    #: Fraction of the unimpaired side's speed dependence the impaired side shows.
    impaired_speed_gain: float = 1.0
    #: Fraction of the able-bodied incline adaptation the impaired side shows.
    impaired_incline_gain: float = 1.0

    @property
    def sides(self) -> tuple[SideParams, SideParams]:
        return (self.left, self.right)


def able_bodied_stride_s(speed_mps: FloatArray | float) -> FloatArray:
    """Stride time of able-bodied adults: stride length grows with sqrt(speed).

    Grieve & Gear (1966, Ergonomics 9:379-399) found stride length rising as a power
    of speed near 0.5 over the walking range; anchored at 1.40 m stride at 1.3 m/s
    (cadence ~111 steps/min, Kirtley, Whittle & Jefferson 1985, J Biomed Eng 7:282).
    """
    v = np.clip(np.asarray(speed_mps, dtype=np.float64), 0.1, 2.0)
    return np.asarray(1.40 / 1.3 * np.sqrt(1.3 / v), dtype=np.float64)


def hemiplegic_stride_s(speed_mps: FloatArray | float) -> FloatArray:
    """Metronome stride time of the emulated hemiplegic gait (paper: 1.1 s / 1.4 s)."""
    v = np.asarray(speed_mps, dtype=np.float64)
    slope = (HEMI_STRIDE_S[1] - HEMI_STRIDE_S[0]) / (HEMI_NOMINAL_MPS - HEMI_SLOW_MPS)
    t = HEMI_STRIDE_S[0] + slope * (v - HEMI_SLOW_MPS)
    return np.asarray(np.clip(t, *HEMI_STRIDE_LIMITS_S), dtype=np.float64)


def _swing_fractions(contra: float, swing_ratio: float, unimpaired_stance: float) -> float:
    """Impaired stance fraction giving the wanted swing ratio (swing = 1 - stance)."""
    impaired_swing = swing_ratio * (1.0 - unimpaired_stance)
    # The impaired toe-off must follow the unimpaired heel strike (double support):
    # stance_R >= 1 - contra.
    return float(max(1.0 - impaired_swing, 1.0 - contra + 0.02))


def make_subject(
    population: str, seed: int, variability: Variability = DEFAULT_VARIABILITY
) -> Subject:
    """Draw a subject of ``population`` from ``seed`` (same seed, same person).

    Between-subject variability (able-bodied adults):
    - amplitude of the hip excursion, sd 8 %, and posture offset, sd 4 deg: together
      with shape and timing these give the ~6 deg between-subject SD of the reference
      data (Schwartz 2008 SD band, controller/data);
    - harmonic shape, sd 1.2/k deg on harmonics k = 2..6;
    - timing of the curve within the cycle, sd 1.5 % of the cycle;
    - cadence, sd 6 % (inter-individual cadence spread at a fixed speed, Grieve & Gear
      1966); contralateral heel strike at 50 +- 1 %;
    - device fit: a sagittal offset of the thigh cuff, sd 2 deg per side.
    Stride-to-stride: stride time CV 2.5 % able-bodied (Hausdorff et al. 1996, J Appl
    Physiol 80:1448: 1.5-3 %), 4 % hemiplegic (Balasubramanian et al. 2009, Gait Posture
    29:408: stride variability roughly doubles after stroke).

    Hemiplegic severity (``variability.severity``, from a separate random stream):
    extension deficit 4 + 2 z deg (>= 0), excursion scale 0.85 - 0.07 z (0.6-1.0);
    with ``speed_asymmetry`` the impaired side keeps 0.7 - 0.2 z (0.3-1.0) of the
    speed dependence, with ``incline_asymmetry`` 0.8 - 0.15 z (0.4-1.0) of the
    incline adaptation (sources in :class:`Variability`).
    """
    if population not in POPULATIONS:
        raise ValueError(f"population must be one of {', '.join(POPULATIONS)}, got {population!r}")
    pop_code = POPULATIONS.index(population)
    rng = np.random.default_rng([pop_code, seed, 0x61E])
    amplitude = rng.normal(1.0, 0.08)
    offset = rng.normal(0.0, 4.0)
    harmonic_sd = np.zeros(2 * normative.N_HARMONICS + 1)
    for k in range(2, normative.N_HARMONICS + 1):
        harmonic_sd[2 * k - 1 : 2 * k + 1] = 1.2 / k
    shape = rng.normal(0.0, 1.0, size=harmonic_sd.shape) * harmonic_sd
    timing = rng.normal(0.0, 0.015)
    cadence = rng.normal(1.0, 0.06)
    sides: list[SideParams] = []
    hemi = population == "hemiplegic"
    contra = rng.normal(HEMI_CONTRA_HS_FRACTION, 0.01) if hemi else rng.normal(0.5, 0.01)
    swing_ratio = rng.normal(HEMI_SWING_RATIO, 0.05)
    stance_r = _swing_fractions(contra, swing_ratio, HEMI_UNIMPAIRED_STANCE)
    for side in range(2):
        side_shape = shape + rng.normal(0.0, 0.3, size=shape.shape) * (harmonic_sd > 0)
        if hemi:
            stance = HEMI_UNIMPAIRED_STANCE if side == 0 else stance_r
        else:
            stance = TEMPLATE_TOE_OFF
        sides.append(
            SideParams(
                amplitude=float(amplitude * rng.normal(1.0, 0.02)),
                offset_deg=float(offset + rng.normal(0.0, 0.5)),
                fit_offset_deg=float(rng.normal(0.0, 2.0)),
                shape_coef=tuple(float(c) for c in side_shape),
                stance_fraction=float(stance),
            )
        )
    rom_scale = float(np.clip(rng.normal(0.85, 0.05), 0.7, 1.0)) if hemi else 1.0
    deficit = float(max(rng.normal(4.0, 1.0), 0.0)) if hemi else 0.0
    z, speed_gain, incline_gain = 0.0, 1.0, 1.0
    if hemi:
        vrng = np.random.default_rng([pop_code, seed, 0x5E7])
        z = float(vrng.standard_normal())
        if variability.severity:
            deficit = max(4.0 + 2.0 * z, 0.0)
            rom_scale = float(np.clip(0.85 - 0.07 * z, 0.6, 1.0))
        if variability.speed_asymmetry:
            speed_gain = float(np.clip(0.7 - 0.2 * z, 0.3, 1.0))
        if variability.incline_asymmetry:
            incline_gain = float(np.clip(0.8 - 0.15 * z, 0.4, 1.0))
    return Subject(
        population=population,
        seed=seed,
        left=sides[0],
        right=sides[1],
        timing_shift=float(timing),
        cadence_factor=float(max(cadence, 0.8)),
        contra_hs_fraction=float(contra),
        stride_cv=0.04 if hemi else 0.025,
        impaired_rom_scale=rom_scale,
        extension_deficit_deg=deficit,
        severity=z if hemi and variability.severity else 0.0,
        impaired_speed_gain=speed_gain,
        impaired_incline_gain=incline_gain,
    )


def incline_delta_deg(psi: FloatArray, incline_deg: FloatArray) -> FloatArray:
    """Change of hip flexion with walking incline (positive = ascent), in degrees.

    Ascent: hip flexion at initial contact rises by roughly 1.4 deg per degree of
    incline while late-stance extension changes little (Lay, Hass & Gregor 2006,
    J Biomech 39:1621: ~27 -> ~40 deg at initial contact at +8.5 deg; McIntosh et al.
    2006, J Biomech 39:2491). Descent: flexion at contact and the overall excursion
    fall, by roughly 0.6 deg per degree at contact (Lay et al. 2006).
    """
    psi = np.asarray(psi)
    inc = np.asarray(incline_deg)
    around_contact = np.cos(2.0 * np.pi * psi)  # +1 at contact, -1 at mid-cycle
    up = np.maximum(inc, 0.0) * (0.9 + 0.5 * around_contact)
    down = np.minimum(inc, 0.0) * (0.35 + 0.25 * around_contact)
    return np.asarray(up + down, dtype=np.float64)


def impairment_delta_deg(psi: FloatArray, incline_deg: FloatArray, subject: Subject) -> FloatArray:
    """Hip deviations of the stiff-knee (knee-braced) impaired side, in degrees.

    Hemiparetic and stiff-knee gait show reduced hip extension in late stance and a
    reduced sagittal excursion (Olney & Richards 1996; Kerrigan et al. 1991, Am J Phys
    Med Rehabil 70:294). The excursion scale is applied in :func:`simulate`; here the
    late-stance extension deficit (a bump centred at 50 % of the cycle) and the
    task-dependent part: without knee flexion, clearing the foot up a slope needs
    extra hip flexion in swing (+0.5 deg per degree of ascent), and weight acceptance
    down a slope happens with less hip flexion at contact (-0.3 deg per degree of
    descent) - the reason the paper's emulated gait deviates differently per task.
    """
    psi = np.asarray(psi)
    inc = np.asarray(incline_deg)
    bump = np.exp(-0.5 * ((np.mod(psi, 1.0) - 0.5) / 0.12) ** 2)
    swing = np.exp(-0.5 * ((np.mod(psi, 1.0) - 0.85) / 0.1) ** 2)
    contact = np.cos(2.0 * np.pi * psi).clip(0.0, None)
    return np.asarray(
        subject.extension_deficit_deg * bump
        + 0.5 * np.maximum(inc, 0.0) * swing
        + 0.3 * np.minimum(inc, 0.0) * contact,
        dtype=np.float64,
    )


def warp_phase(phase: FloatArray, stance_fraction: float) -> FloatArray:
    """Map own phase to template phase so own toe-off lands on the template's."""
    p = np.asarray(phase, dtype=np.float64)
    to = stance_fraction
    return np.where(
        p < to,
        p * TEMPLATE_TOE_OFF / to,
        TEMPLATE_TOE_OFF + (p - to) * (1.0 - TEMPLATE_TOE_OFF) / (1.0 - to),
    )


@dataclass
class GaitRecording:
    """A simulated trial at 100 Hz. Arrays are indexed [sample] or [sample, side]."""

    time_s: FloatArray
    hip_deg: FloatArray
    phase_pct: FloatArray
    heel_strike: NDArray[np.bool_]
    speed_mps: FloatArray
    incline_deg: FloatArray
    task: NDArray[np.str_]
    subject: Subject
    rate_hz: float = RATE_HZ
    meta: dict[str, object] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.time_s)

    def heel_strike_indices(self, side: int) -> IntArray:
        return np.flatnonzero(self.heel_strike[:, side]).astype(np.int64)

    def write_csv(self, path: str | Path) -> None:
        with Path(path).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_HEADER)
            for i in range(len(self)):
                w.writerow(
                    (
                        f"{self.time_s[i]:.2f}",
                        f"{self.hip_deg[i, 0]:.4f}",
                        f"{self.hip_deg[i, 1]:.4f}",
                        f"{self.phase_pct[i, 0]:.3f}",
                        f"{self.phase_pct[i, 1]:.3f}",
                        int(self.heel_strike[i, 0]),
                        int(self.heel_strike[i, 1]),
                    )
                )


def _per_sample_conditions(
    segments: Sequence[Segment], n: int, rate_hz: float
) -> tuple[FloatArray, FloatArray, NDArray[np.str_]]:
    speed = np.empty(n)
    incline = np.empty(n)
    task = np.empty(n, dtype="<U2")
    start = 0
    for seg in segments:
        count = round(seg.duration_s * rate_hz)
        stop = min(start + count, n)
        if stop <= start:
            break
        frac = np.arange(stop - start) / max(count, 1)
        v_end = seg.end_speed_mps if seg.end_speed_mps is not None else seg.speed_mps
        i0, i1 = seg.signed_incline_deg
        speed[start:stop] = seg.speed_mps + (v_end - seg.speed_mps) * frac
        incline[start:stop] = i0 + (i1 - i0) * frac
        task[start:stop] = seg.task
        start = stop
    speed[start:] = speed[start - 1]
    incline[start:] = incline[start - 1]
    task[start:] = task[start - 1]
    # A change between segments is walked into over ~1 s, not stepped: a treadmill
    # belt takes about that long to change speed, and a ramp starts over a stride.
    kernel = np.ones(round(rate_hz)) / round(rate_hz)
    pad = len(kernel)

    def smooth(x: FloatArray) -> FloatArray:
        return np.convolve(np.pad(x, pad, mode="edge"), kernel, mode="same")[pad:-pad]

    return smooth(speed), smooth(incline), task


def _side_phase(hs: IntArray, n: int, offset: int) -> FloatArray:
    """Linear phase in [0, 1) between heel strikes, for samples offset..offset+n-1."""
    idx = np.arange(offset, offset + n)
    k = np.searchsorted(hs, idx, side="right") - 1
    return np.asarray((idx - hs[k]) / (hs[k + 1] - hs[k]), dtype=np.float64)


def simulate(
    subject: Subject,
    segments: Sequence[Segment],
    seed: int,
    rate_hz: float = RATE_HZ,
    variability: Variability = DEFAULT_VARIABILITY,
    donning_offset_deg: tuple[float, float] | None = None,
    events: Sequence[TrialEvent] = (),
) -> GaitRecording:
    """Simulate ``subject`` walking through ``segments``; same arguments, same output.

    ``events`` (trial time): the patient stops, walks on, trips or follows a new belt
    speed (:mod:`controller.sim.events`, with the sources of each model). Without
    events the recording is the steady walk, exactly as it always was.

    One call is one trial, i.e. one donning of the device (see :class:`Variability`).
    ``donning_offset_deg`` replaces the trial's drawn per-donning cuff offset (the draw
    is still made, so the other streams are unchanged): a device that walks one donning
    in several calls (the simulated exoskeleton's chunks) keeps its cuffs where they
    are. ``meta["sensor_offset_deg"]`` is the constant sensor offset of the donning per
    side (fit + per-donning): what the encoders read with the patient standing at
    anatomical neutral, which zeroing subtracts (:func:`zero_reading_deg`).
    """
    if not segments:
        raise ValueError("at least one segment is needed")
    if events:
        steady = simulate(
            subject,
            speed_segments(segments, events),
            seed,
            rate_hz,
            variability,
            donning_offset_deg,
        )
        standing = steady.meta["sensor_offset_deg"]
        assert isinstance(standing, tuple)
        return apply_events(steady, events, standing, seed)
    rng = np.random.default_rng([subject.seed, POPULATIONS.index(subject.population), seed])
    # Trial-level variability has its own stream, so switching it off leaves the rest
    # of the recording bit-identical.
    vrng = np.random.default_rng([subject.seed, POPULATIONS.index(subject.population), seed, 0xD0])
    total_s = sum(s.duration_s for s in segments)
    n = round(total_s * rate_hz)
    pre = round(3.0 * rate_hz)  # walking already under way when the recording starts
    post = round(4.0 * rate_hz)
    m = pre + n + post
    speed_n, incline_n, task_n = _per_sample_conditions(segments, n, rate_hz)
    speed_all = np.concatenate([np.full(pre, speed_n[0]), speed_n, np.full(post, speed_n[-1])])
    incline_all = np.concatenate(
        [np.full(pre, incline_n[0]), incline_n, np.full(post, incline_n[-1])]
    )
    hs_left, hs_right = _heel_strikes(subject, speed_all, rate_hz, variability, rng, vrng)

    hip = np.empty((n, 2))
    phase = np.empty((n, 2))
    strikes = np.zeros((n, 2), dtype=bool)
    sl = slice(pre, pre + n)
    drift = _posture_drift(variability, m, rate_hz, vrng)
    redon = vrng.standard_normal(2) * variability.redon_sd_deg
    if donning_offset_deg is not None:
        redon = np.asarray(donning_offset_deg, dtype=np.float64)
    for side, (hs, params) in enumerate(zip((hs_left, hs_right), subject.sides, strict=True)):
        angle, ph = _side_angle(
            subject, side, params, hs, speed_all, incline_all, drift, redon[side], rate_hz, rng
        )
        hip[:, side] = angle[sl]
        phase[:, side] = ph[sl] * 100.0
        inside = hs[(hs >= pre) & (hs < pre + n)] - pre
        strikes[inside, side] = True

    return GaitRecording(
        time_s=np.arange(n) / rate_hz,
        hip_deg=hip,
        phase_pct=phase,
        heel_strike=strikes,
        speed_mps=speed_n,
        incline_deg=incline_n,
        task=task_n,
        subject=subject,
        rate_hz=rate_hz,
        meta={
            "segments": [s.__dict__ for s in segments],
            "seed": seed,
            "sensor_offset_deg": tuple(
                float(redon[k] + p.fit_offset_deg) for k, p in enumerate(subject.sides)
            ),
        },
    )


def _left_strides(
    subject: Subject, speed_all: FloatArray, rate_hz: float, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Left (reference) heel strike times and the stride from each, in samples of the
    padded timeline ``speed_all`` spans."""
    m = len(speed_all)
    hemi = subject.population == "hemiplegic"
    # Start early and stop late enough that every sample, on both sides, lies between
    # two heel strikes (the slowest stride is under 4 s).
    t = -(1.0 + rng.uniform(0.0, 1.0)) * 4.0 * rate_hz
    left_times: list[float] = []
    strides: list[float] = []
    while True:
        i = int(np.clip(t, 0, m - 1))
        base = (
            hemiplegic_stride_s(speed_all[i])
            if hemi
            else able_bodied_stride_s(speed_all[i]) * subject.cadence_factor
        )
        stride = float(base) * (1.0 + subject.stride_cv * rng.standard_normal()) * rate_hz
        left_times.append(t)
        strides.append(stride)
        if t > m + rate_hz:
            break
        t += stride
    return np.asarray(left_times), np.asarray(strides)


def _heel_strikes(
    subject: Subject,
    speed_all: FloatArray,
    rate_hz: float,
    var: Variability,
    rng: np.random.Generator,
    vrng: np.random.Generator,
) -> tuple[IntArray, IntArray]:
    """Left and right heel strike indices in the padded timeline: the right one a
    fraction of each left stride later (asynchronous pacing on the impaired side)."""
    hemi = subject.population == "hemiplegic"
    lt, st = _left_strides(subject, speed_all, rate_hz, rng)
    contra = subject.contra_hs_fraction + 0.01 * rng.standard_normal(len(lt))
    if hemi and var.pacing_async_sd > 0:
        phi = var.pacing_async_ar
        e = vrng.standard_normal(len(lt)) * var.pacing_async_sd * np.sqrt(1.0 - phi**2)
        e[0] = vrng.standard_normal() * var.pacing_async_sd
        contra = contra + lfilter([1.0], [1.0, -phi], e)
        # The impaired heel strike stays inside the unimpaired stride.
        contra = np.clip(contra, 0.55, 0.95)
    rt = lt + contra * st
    hs_left = np.round(lt).astype(np.int64)
    hs_right = np.round(rt).astype(np.int64)
    hs_right = hs_right[np.concatenate([[True], np.diff(hs_right) > 0])]
    return hs_left, hs_right


def _posture_drift(
    var: Variability, m: int, rate_hz: float, vrng: np.random.Generator
) -> FloatArray:
    """Posture drift: one Ornstein-Uhlenbeck process (pelvic tilt) for both hips."""
    drift = np.zeros(m)
    if var.posture_drift_sd_deg > 0:
        a_d = np.exp(-(1.0 / rate_hz) / var.posture_drift_tau_s)
        w = vrng.standard_normal(m) * var.posture_drift_sd_deg * np.sqrt(1.0 - a_d**2)
        w[0] = vrng.standard_normal() * var.posture_drift_sd_deg
        drift = lfilter([1.0], [1.0, -a_d], w)
    return drift


def _side_angle(
    subject: Subject,
    side: int,
    params: SideParams,
    hs: IntArray,
    speed_all: FloatArray,
    incline_all: FloatArray,
    drift: FloatArray,
    redon: float,
    rate_hz: float,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """One side's hip angle (deg) and linear phase ([0, 1)) over the padded timeline,
    between its heel strikes ``hs``."""
    m = len(speed_all)
    a_noise = np.exp(-(1.0 / rate_hz) / 0.05)
    ph = _side_phase(hs, m, 0)
    psi = warp_phase(ph, params.stance_fraction) + subject.timing_shift
    impaired = subject.population == "hemiplegic" and side == 1
    v_side = speed_all
    inc_side = incline_all
    if impaired:
        # Speed- and incline-dependent asymmetry (Variability): the impaired side
        # follows only part of the change from the slow emulated speed / level.
        v_side = HEMI_SLOW_MPS + subject.impaired_speed_gain * (speed_all - HEMI_SLOW_MPS)
        inc_side = subject.impaired_incline_gain * incline_all
    coef = normative.coefficients_at_speed(v_side) + np.asarray(params.shape_coef)
    basis = normative.fourier_basis(np.mod(psi, 1.0), normative.N_HARMONICS)
    curve = np.sum(basis * coef, axis=-1)
    mean = coef[:, 0]
    # Stride-to-stride jitter of excursion (3 %) and posture (0.7 deg), interpolated
    # between heel strikes so the trajectory stays continuous.
    amp_k = 1.0 + 0.03 * rng.standard_normal(len(hs))
    off_k = 0.7 * rng.standard_normal(len(hs))
    samples = np.arange(m)
    amp = np.interp(samples, hs, amp_k) * params.amplitude
    off = np.interp(samples, hs, off_k)
    if impaired:
        amp = amp * subject.impaired_rom_scale
    angle = mean + amp * (curve - mean) + params.offset_deg + off
    angle += incline_delta_deg(psi, inc_side) + drift + redon
    if impaired:
        angle += impairment_delta_deg(psi, incline_all, subject)
    # Soft-tissue and strap artefact (low-pass, 0.4 deg; thigh soft-tissue artefact
    # reaches a few degrees, Stagni et al. 2005 Clin Biomech 20:320) and encoder
    # noise (0.05 deg white).
    artefact = lfilter([np.sqrt(1 - a_noise**2) * 0.4], [1.0, -a_noise], rng.standard_normal(m))
    angle += artefact + 0.05 * rng.standard_normal(m) + params.fit_offset_deg
    return angle, ph


#: Residual of zeroing with the patient standing (deg, sd per side): the posture the
#: clinician zeroes on is the patient's quiet stance at that moment, which sways and is
#: not the same each time they stand up. Sagittal hip-angle sway in quiet stance,
#: measured with laser displacement sensors, is a few tenths of a degree in young
#: adults (Aramaki et al. 2001, Exp Brain Res 136:463-473; Sasagawa et al. 2009,
#: Neurosci Lett 450:27-31), and postural sway after stroke is about twice that of
#: age-matched controls (Marigold & Eng 2006, Gait Posture 23:249-255). 1 deg per side
#: is that doubled sway with the between-stand repeatability on top, an upper-side
#: estimate (the protocol TOML's ``[zeroing] residual_sd_deg`` changes it); it is not
#: tuned to any result.
ZERO_RESIDUAL_SD_DEG = 1.0


def zero_reading_deg(
    sensor_offset_deg: Sequence[float], seed: int, residual_sd_deg: float = ZERO_RESIDUAL_SD_DEG
) -> FloatArray:
    """What zeroing at a donning reads per side: the donning's sensor offset (fit +
    per-donning cuff offset) plus a standing residual of sd ``residual_sd_deg``, drawn
    from ``seed`` (the donning's). Subtracting it leaves ``-residual`` on the angles."""
    residual = np.random.default_rng([seed, 0x2E50]).standard_normal(2) * residual_sd_deg
    return np.asarray(sensor_offset_deg, dtype=np.float64) + residual


def donning_offset_deg(subject: Subject, donning: int, variability: Variability) -> FloatArray:
    """The per-donning cuff offset of ``subject``'s donning number ``donning`` (sd
    ``variability.redon_sd_deg`` per side), for a device that keeps one donning across
    several simulated stretches (the runtime's simulated exoskeleton)."""
    pop = POPULATIONS.index(subject.population)
    rng = np.random.default_rng([subject.seed, pop, donning, 0xD0])
    return rng.standard_normal(2) * variability.redon_sd_deg
