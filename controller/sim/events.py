"""How the simulated patient stops, starts, trips and follows the belt speed.

:func:`controller.sim.gait.simulate` walks steadily; a trial's events
(:mod:`controller.core.events`) turn that walk into what a treadmill session is. The
modelling choices and their sources:

- **Termination** (``stop``). Planned gait termination is completed over two steps
  after the stop cue: the step on which braking starts and the final step that brings
  the feet together (Jian, Winter, Ishac & Gilchrist 1993, Gait Posture 1:9-22; the
  review of Sparrow & Tirosh 2005, Gait Posture 22:362-371). From the cue, the walk
  blends into standing (smoothstep) until the second heel strike after it, the last one
  the force plate reports; from then on the patient stands.
- **Standing.** Quiet stance: both hips at the standing posture (what zeroing reads:
  anatomical neutral plus the cuffs' offsets, :func:`controller.sim.gait.zero_reading_deg`)
  with sway. Sagittal hip sway in quiet stance is a few tenths of a degree in young
  adults (Aramaki et al. 2001, Exp Brain Res 136:463-473) and about twice that after
  stroke (Marigold & Eng 2006, Gait Posture 23:249-255): an Ornstein-Uhlenbeck process
  of sd :data:`SWAY_SD_DEG` and time constant :data:`SWAY_TAU_S` (sway's power lies
  below 1 Hz), on top of the sensor noise the walk has too.
- **Initiation** (``walk``). Steady walking is reached within the first one to two steps
  (Jian et al. 1993): the walk blends in from standing until the second heel strike
  after the cue. The walk resumes where it stopped (the gait's own clock is held while
  the patient stands), so its strides are the patient's own.
- **Trip** (``trip``): an obstacle caught by the foot in swing. Eng, Winter & Patla
  (1994, Exp Brain Res 102:339-349) and Schillings et al. (2000, J Neurophysiol
  83:2093-2102) describe two recovery strategies: in early swing the *elevating*
  strategy (more hip and knee flexion of the swing limb, which is lifted over the
  obstacle; its swing lasts longer), in late swing the *lowering* strategy (the foot is
  put down at once, short of the obstacle: a short step with less hip flexion, followed by
  a longer one). The tripped side is the one in swing at the event (else the next to
  enter it). The size of the elevating response's extra hip flexion
  (:data:`TRIP_EXTRA_FLEXION_DEG`), the swing's prolongation (:data:`TRIP_SWING_STRETCH`)
  and the lowering step's flexion deficit (:data:`TRIP_LOWERING_FLEXION_DEG`) are our
  assumptions, of the size of those responses' hip excursions; nothing was fitted to a
  result. The stride after the
  perturbed one takes up the time difference, so the gait's rhythm is kept.
- **Belt speed** (``speed``): the walk follows the new speed over about a second, as
  between the simulator's segments (a belt takes about that long to change speed).

Truth: a side's phase is undefined (NaN) from its last heel strike before standing to
its first heel strike after walking resumes; ``meta["walking"]`` marks the samples where
the patient walks; ``meta["event_windows"]`` gives each event's window (what a walking
state or a confidence should flag), used by the evaluation's event figures.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from controller.core.events import EventKind, TrialEvent

if TYPE_CHECKING:
    from controller.sim.gait import GaitRecording, Segment

FloatArray = NDArray[np.float64]

#: Steps of termination and of initiation (Jian et al. 1993).
TERMINATION_STEPS = 2
INITIATION_STEPS = 2
#: Quiet-stance hip sway after stroke (see the module's sources), deg and s.
SWAY_SD_DEG = 0.5
SWAY_TAU_S = 0.5
#: Elevating strategy: extra hip flexion of the tripped swing limb, and how much longer
#: the rest of its swing lasts (our assumptions, see the module).
TRIP_EXTRA_FLEXION_DEG = 15.0
TRIP_SWING_STRETCH = 0.3
#: Lowering strategy: the foot is down this soon after the trip (a short step), s, with
#: this much less hip flexion, recovered over the following stance (our assumption: the
#: foot lands short, in front of the obstacle, with the hip less flexed).
TRIP_LOWERING_STEP_S = 0.12
TRIP_LOWERING_FLEXION_DEG = 10.0
TRIP_LOWERING_RECOVERY_S = 0.3
#: How long after the perturbed step an event's window lasts (the recovery stride), s.
TRIP_WINDOW_AFTER_S = 0.5


@dataclass(frozen=True)
class EventWindow:
    """Where an event's effect lies in a recording (sample indices, [start, stop))."""

    kind: str
    at: int
    start: int
    stop: int
    #: Trips: the tripped side (0 left, 1 right) and the strategy; stops: the last heel
    #: strike and where walking resumes.
    side: int = -1
    strategy: str = ""
    last_heel_strike: int = -1
    resume: int = -1

    def record(self) -> dict[str, Any]:
        return dict(self.__dict__)


def speed_segments(segments: Sequence[Segment], events: Sequence[TrialEvent]) -> list[Segment]:
    """``segments`` split at each ``speed`` event, the rest of the trial at the new speed
    (the simulator smooths the change over about a second)."""
    from controller.sim.gait import Segment

    out = list(segments)
    for ev in (e for e in events if e.kind == EventKind.SPEED):
        split: list[Segment] = []
        t = 0.0
        for seg in out:
            end = t + seg.duration_s
            if t < ev.at_s < end:
                split.append(Segment(seg.task, seg.speed_mps, ev.at_s - t, seg.incline_deg))
                split.append(Segment(seg.task, ev.speed_mps, end - ev.at_s, seg.incline_deg))
            elif ev.at_s <= t:
                split.append(Segment(seg.task, ev.speed_mps, seg.duration_s, seg.incline_deg))
            else:
                split.append(seg)
            t = end
        out = split
    return out


def _smoothstep(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(x * x * (3.0 - 2.0 * x), dtype=np.float64)


def _ou(n: int, sd: float, tau_s: float, rate_hz: float, rng: np.random.Generator) -> FloatArray:
    """An Ornstein-Uhlenbeck process per side, (n, 2), stationary sd ``sd``."""
    a = np.exp(-(1.0 / rate_hz) / tau_s)
    w = rng.standard_normal((n, 2)) * sd * np.sqrt(1.0 - a**2)
    out = np.empty((n, 2))
    prev = rng.standard_normal(2) * sd
    for i in range(n):  # n is a stance's samples: a few thousand at most
        prev = a * prev + w[i]
        out[i] = prev
    return out


def _sway(n: int, rate_hz: float, rng: np.random.Generator) -> FloatArray:
    """What the encoders add to the standing posture, per side, (n, 2): quiet-stance
    sway, and the soft-tissue artefact and encoder noise of the walk (the simulator's
    own: low-pass 0.4 deg over 50 ms, white 0.05 deg; controller/sim/gait.py)."""
    sway = _ou(n, SWAY_SD_DEG, SWAY_TAU_S, rate_hz, rng)
    artefact = _ou(n, 0.4, 0.05, rate_hz, rng)
    return sway + artefact + 0.05 * rng.standard_normal((n, 2))


def _strikes_after(hs: NDArray[np.bool_], k: int, count: int) -> int | None:
    """The ``count``-th heel strike (either side) at or after sample ``k``."""
    idx = np.flatnonzero(hs[k:].any(axis=1))
    return None if len(idx) < count else int(idx[count - 1]) + k


def apply_events(
    rec: GaitRecording,
    events: Sequence[TrialEvent],
    standing_deg: Sequence[float],
    seed: int,
) -> GaitRecording:
    """The recording ``rec`` (a steady walk) with its stops, walks and trips performed.

    ``standing_deg``: what the encoders read per side with the patient standing (the
    donning's sensor offsets). ``speed`` events are the segments' business
    (:func:`speed_segments`) and are ignored here. Deterministic in ``seed``.
    """
    from controller.sim.gait import GaitRecording

    rate = rec.rate_hz
    n = len(rec)
    hip, phase, hs = rec.hip_deg.copy(), rec.phase_pct.copy(), rec.heel_strike.copy()
    walking = np.ones(n, dtype=bool)
    windows: list[EventWindow] = []
    rng = np.random.default_rng([seed, 0x57A9])
    ordered = [e for e in events if e.kind in (EventKind.STOP, EventKind.WALK)]
    i = 0
    while i < len(ordered):
        stop = ordered[i]
        walk = ordered[i + 1] if i + 1 < len(ordered) else None
        i += 2
        k_s = round(stop.at_s * rate)
        if k_s >= n:
            break
        k_w = n if walk is None else min(n, round(walk.at_s * rate))
        win = _stop(hip, phase, hs, walking, k_s, k_w, standing_deg, rate, rng)
        windows.append(win)
    for ev in events:
        if ev.kind == EventKind.TRIP:
            k = round(ev.at_s * rate)
            if k < n and walking[k]:
                trip = _trip(rec, hip, phase, hs, k)
                if trip is not None:
                    windows.append(trip)
    meta = dict(rec.meta)
    meta["events"] = [e.record() for e in events]
    meta["walking"] = walking
    meta["event_windows"] = [w.record() for w in sorted(windows, key=lambda w: w.at)]
    return GaitRecording(
        time_s=rec.time_s,
        hip_deg=hip,
        phase_pct=phase,
        heel_strike=hs,
        speed_mps=rec.speed_mps,
        incline_deg=rec.incline_deg,
        task=rec.task,
        subject=rec.subject,
        rate_hz=rate,
        meta=meta,
    )


def _stop(
    hip: FloatArray,
    phase: FloatArray,
    hs: NDArray[np.bool_],
    walking: NDArray[np.bool_],
    k_s: int,
    k_w: int,
    standing_deg: Sequence[float],
    rate: float,
    rng: np.random.Generator,
) -> EventWindow:
    """Terminate at ``k_s``, stand, and initiate at ``k_w`` (in place). The gait's clock
    is held while standing: walking after ``k_w`` is the walk that followed the last
    heel strike, shifted."""
    n = len(hip)
    k_end = _strikes_after(hs, k_s + 1, TERMINATION_STEPS)
    k_end = min(n - 1, k_s + round(1.5 * rate)) if k_end is None else min(k_end, n - 1)
    if k_w <= k_end:
        k_w = k_end + 1
    base_hip, base_phase, base_hs = hip.copy(), phase.copy(), hs.copy()
    stand = np.asarray(standing_deg, dtype=np.float64)
    n_stand = max(0, min(k_w, n) - k_end)
    # Sway, soft tissue and encoder noise on the standing posture.
    sway = _sway(n - k_end, rate, rng)
    # Termination: blend the walk into standing between the cue and the last heel strike.
    ramp = _smoothstep((np.arange(k_s, k_end + 1) - k_s) / max(k_end - k_s, 1))[:, None]
    target = stand + sway[0]
    hip[k_s : k_end + 1] = (1 - ramp) * base_hip[k_s : k_end + 1] + ramp * target
    hs[k_end + 1 :] = False
    last_hs = [int(np.flatnonzero(base_hs[: k_end + 1, s])[-1]) for s in range(2)]
    # Standing.
    hip[k_end : k_end + n_stand] = stand + sway[:n_stand]
    walking[k_end : k_end + n_stand] = False
    for s in range(2):
        phase[last_hs[s] :, s] = np.nan
    resume = k_end + n_stand
    if resume < n:
        # Initiation: the walk after the last heel strike, from where it stopped.
        shift = resume - k_end
        m = n - resume
        walk_hip = base_hip[k_end : k_end + m]
        walk_phase = base_phase[k_end : k_end + m]
        walk_hs = base_hs[k_end : k_end + m].copy()
        walk_hs[0] = False  # the final heel strike happened already
        first = _strikes_after(walk_hs, 1, INITIATION_STEPS)
        k_in = m - 1 if first is None else first
        w = _smoothstep(np.arange(m) / max(k_in, 1))[:, None]
        hip[resume:] = w * walk_hip + (1 - w) * (stand + sway[shift : shift + m])
        hs[resume:] = walk_hs
        for s in range(2):
            ph = walk_phase[:, s].copy()
            own = np.flatnonzero(walk_hs[:, s])
            ph[: own[0] if len(own) else m] = np.nan  # undefined until its first heel strike
            phase[resume:, s] = ph
    return EventWindow(
        kind=EventKind.STOP.value,
        at=k_s,
        start=max(last_hs),
        stop=resume,
        last_heel_strike=max(last_hs),
        resume=resume,
    )


def perturb_swing(rec: GaitRecording, k: int) -> EventWindow | None:
    """A trip at sample ``k`` of ``rec``, performed in place on its arrays (the simulated
    exoskeleton's live trip); the window, or None if no side swings soon enough."""
    return _trip(rec, rec.hip_deg, rec.phase_pct, rec.heel_strike, k)


def _trip(
    rec: GaitRecording,
    hip: FloatArray,
    phase: FloatArray,
    hs: NDArray[np.bool_],
    k: int,
) -> EventWindow | None:
    """Perturb the stride of the side in swing at sample ``k`` (in place)."""
    n = len(hip)
    for look in range(round(1.5 * rec.rate_hz)):
        j = k + look
        if j >= n:
            return None
        for s in range(2):
            stance = 100.0 * rec.subject.sides[s].stance_fraction
            if np.isfinite(phase[j, s]) and phase[j, s] > stance:
                return _perturb(rec, hip, phase, hs, j, s, stance)
    return None


def _perturb(
    rec: GaitRecording,
    hip: FloatArray,
    phase: FloatArray,
    hs: NDArray[np.bool_],
    k: int,
    side: int,
    stance_pct: float,
) -> EventWindow | None:
    rate, n = rec.rate_hz, len(hip)
    own = np.flatnonzero(hs[:, side])
    after = own[own > k]
    before = own[own <= k]
    if len(after) < 2 or not len(before):
        return None
    h, h2 = int(after[0]), int(after[1])
    progress = (phase[k, side] - stance_pct) / (100.0 - stance_pct)
    rest = h - k
    if progress < 0.5:
        strategy = "elevating"
        h_new = k + round(rest * (1.0 + TRIP_SWING_STRETCH))
    else:
        strategy = "lowering"
        h_new = k + max(1, min(rest - 1, round(TRIP_LOWERING_STEP_S * rate)))
    h_new = min(h_new, h2 - round(0.3 * (h2 - h)))
    # Time warp of this side's samples k..h2: k->k, h_new->h, h2->h2 (the next stride
    # takes up the difference), then the elevating response's extra flexion.
    idx = np.arange(k, h2 + 1, dtype=np.float64)
    src = np.interp(idx, [k, h_new, h2], [k, h, h2])
    base = hip[:, side].copy()
    hip[k : h2 + 1, side] = np.interp(src, np.arange(n), base)
    if strategy == "elevating":
        x = (idx[: h_new - k + 1] - k) / max(h_new - k, 1)
        hip[k : h_new + 1, side] += TRIP_EXTRA_FLEXION_DEG * np.sin(np.pi * x)
    else:
        end = min(n - 1, h_new + round(TRIP_LOWERING_RECOVERY_S * rate))
        x = (np.arange(k, end + 1) - k) / max(end - k, 1)
        hip[k : end + 1, side] -= TRIP_LOWERING_FLEXION_DEG * np.sin(np.pi * x)
    hs[h, side] = False
    hs[h_new, side] = True
    prev = int(before[-1])
    phase[prev:h_new, side] = 100.0 * (np.arange(prev, h_new) - prev) / (h_new - prev)
    phase[h_new:h2, side] = 100.0 * (np.arange(h_new, h2) - h_new) / (h2 - h_new)
    stop = min(n, h_new + round(TRIP_WINDOW_AFTER_S * rate))
    return EventWindow(
        kind=EventKind.TRIP.value, at=k, start=k, stop=stop, side=side, strategy=strategy
    )
