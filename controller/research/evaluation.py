"""Offline streaming evaluation of the adaptation methods on the paper's protocol.

``hipexo evaluate`` runs this. For each simulated subject and forgetting case, every
trial of the protocol is simulated once; the frozen features of every sample are
computed once per trial and side and shared by all methods (the blocks never
change, so this is exact). Each method then streams through the trials at the
paper's rates: a phase estimate at every 100 Hz sample from the head in force at
that sample, an update every third heel strike of each side on the last two cycles,
its new head in force from the next tick on (``update_delay_ticks``). The estimate
is mapped to torque with the trial's task profile; torque RMSE is taken against the
same profile evaluated at the true phase, as in the paper.

Metrics are taken over the adaptation part of each trial (after the 10 s
stabilization). Results are averaged over subjects, limbs and trials.

Heel strikes (``heel_strike_source``) come from the force plate, a simulated heel
switch, or the hip encoders (causal trigger, labels re-timed over the retrospective
window, with the able-bodied or a per-patient offset): :func:`heel_strike_labels`
computes them once per trial and side, shared by all methods, with their timing error
against the force plate. The simulated cohort's variability is the protocol's.
"""

from __future__ import annotations

import copy
import typing
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.adaptation.adapter import (
    METHODS,
    SideAdapter,
    UpdateResult,
    backward_labels,
    fit_head_lstsq,
    make_sample,
)
from controller.adaptation.manifold import GaitManifold, cycles_of
from controller.adaptation.schedule import AdaptationSchedule, Due
from controller.control.gait_events import (
    HEEL_STRIKE_OFFSET_FILE,
    ContraFusion,
    FootswitchModel,
    TimingError,
    detect_heel_strikes,
    fit_heel_strike_offset,
    load_contra_fusion,
    load_heel_strike_offset,
    refine_heel_strikes,
    timing_error,
)
from controller.control.torque import TorqueProfiles
from controller.core.config import AssistConfig, Config
from controller.core.tables import (
    EVALUATION_HEEL_STRIKE_NAMES,
    KINEMATIC_CALIBRATED,
    HeelStrikeSource,
)
from controller.estimator.phase import phase_from_cos_sin
from controller.estimator.tcn import TCN, head_numpy, phase_rmse_pct, stream_features
from controller.research.events import (
    SideFigures,
    interruptions,
    run_gate,
    side_figures,
    summarise_events,
)
from controller.research.protocol import PAIR_NAMES, Protocol, TrialSpec, Zeroing, pair_name
from controller.sim import gait

FloatArray = NDArray[np.float64]
SIDES = ("left", "right")
#: References computed by the evaluation rather than streamed by a SideAdapter:
#: ``head_lstsq_bound`` is the linear head fitted offline, per side, by ridge least
#: squares on all of the patient's labelled data of the protocol (every trial of both
#: forgetting cases, after stabilization, with the heel-strike source's labels): the
#: best any adaptation of the head can do on this patient. It never updates.
REFERENCES = ("head_lstsq_bound",)
EVAL_METHODS = (*METHODS, *REFERENCES)


def zero_recording(rec: gait.GaitRecording, zeroing: Zeroing, seed: int) -> gait.GaitRecording:
    """The trial as the clinic's loop sees it after zeroing at its donning: the reading
    with the patient standing (:func:`gait.zero_reading_deg`: the donning's fit and cuff
    offsets plus a standing residual) subtracted from every sample. Unchanged when
    zeroing is off."""
    if not zeroing.enabled:
        return rec
    offset = rec.meta.get("sensor_offset_deg")
    if offset is None:
        raise ValueError("zeroing needs a simulated recording (meta sensor_offset_deg)")
    zero = gait.zero_reading_deg(
        typing.cast(tuple[float, float], offset), seed, zeroing.residual_sd_deg
    )
    return replace(rec, hip_deg=rec.hip_deg - zero, meta={**rec.meta, "zero_deg": tuple(zero)})


@dataclass
class Baseline:
    models: list[TCN]
    manifold: GaitManifold
    #: MFA-to-heel-contact interval (fraction of the stride) fitted on able-bodied
    #: training data; None when configs/models has no heel_strike_offset.json.
    heel_strike_offset: float | None = None
    #: The contralateral fusion fitted beside it (same file); None: flexion maximum only.
    contra_fusion: ContraFusion | None = None

    @classmethod
    def load(cls, models_dir: Path, contra_fusion: bool = False) -> Baseline:
        """The baseline in ``models_dir``; ``contra_fusion``: with the contralateral
        fusion of kinematic labels fitted beside the offset (``[heel_strikes]
        contralateral_fusion``), else the flexion maximum alone."""
        missing = [
            p for p in ("left.pt", "right.pt", "manifold.json") if not (models_dir / p).exists()
        ]
        if missing:
            raise FileNotFoundError(
                f"baseline model files missing in {models_dir}: {', '.join(missing)} "
                "(run 'hipexo train-baseline')"
            )
        offset_file = models_dir / HEEL_STRIKE_OFFSET_FILE
        return cls(
            [TCN.load(models_dir / f"{s}.pt") for s in SIDES],
            GaitManifold.load(models_dir / "manifold.json"),
            load_heel_strike_offset(offset_file) if offset_file.exists() else None,
            load_contra_fusion(offset_file) if contra_fusion else None,
        )


@dataclass
class TrialOutcome:
    phase: str
    task: str
    pair: str | None
    phase_rmse_pct: list[float]  # per side
    torque_rmse_nm: list[float]  # per side
    updates: int
    replayed_tasks: list[str]
    #: Retention test (testing trials only): the same trial with adaptation frozen at the
    #: head the forgetting trial left (no update in any testing trial).
    retention_phase_rmse_pct: list[float] | None = None
    retention_torque_rmse_nm: list[float] | None = None
    #: Updates the stability-plasticity gate skipped in this trial.
    skipped: int = 0
    #: Trials with events: the gate's figures per side (controller/research/events.py).
    events: list[SideFigures] | None = None


@dataclass
class MethodRun:
    method: str
    subject: int
    case: str
    trials: list[TrialOutcome] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    update_time_s: list[float] = field(default_factory=list)
    rejected: int = 0
    #: Adam steps of every trained update.
    steps: list[int] = field(default_factory=list)


@dataclass
class SubjectOutcome:
    subject: int
    runs: list[MethodRun]
    latents: dict[str, FloatArray]  # personalization task -> (n, 3) latent of left cycles
    simulated_s: float
    #: Timing of the label heel strikes against the force plate, one entry per trial
    #: and side (empty with force-plate labels): gait_events.TimingError + stride_ms.
    heel_strike_timing: list[dict[str, float]] = field(default_factory=list)


def stream_side(
    adapter: SideAdapter,
    feats: FloatArray,
    rec: gait.GaitRecording,
    side: int,
    manifold: GaitManifold,
    start: int,
    cfg: Config,
    task_label: str,
    rf: int,
    delay_ticks: int = 1,
    on_update: Callable[[int, UpdateResult], None] | None = None,
    heel_strikes: NDArray[np.int64] | None = None,
    label_strikes: NDArray[np.int64] | None = None,
    adapt: bool = True,
    interrupts: NDArray[np.int64] | None = None,
) -> FloatArray:
    """Phase estimates (%) for one side of a trial, adapting from sample ``start`` on.

    ``adapt=False``: the head stays as it is for the whole trial (the retention test).

    The estimate at sample i uses the head in force at i; an update triggered at a
    heel strike takes effect ``delay_ticks`` later. ``rf`` is the model's window: the
    first cycle handed over needs that much history. ``heel_strikes`` replaces the
    recording's force-plate events (e.g. with a kinematic detector's); labels then come
    from them too, as they would on a device without a force plate.
    ``label_strikes`` (same length as ``heel_strikes``) gives each trigger its own,
    retrospectively refined, label time (:func:`refine_heel_strikes`); an update
    always fires at its trigger, which is never before its label.
    """
    n = len(rec)
    if not adapt:
        return adapter.predict_phase(feats)
    est = np.full(n, np.nan)
    t_prev = 0
    dues = scheduled_updates(cfg, rec, side, start, heel_strikes, label_strikes, interrupts)
    for due in dues:
        if not due.fits(rf):
            continue
        bounds = np.asarray(due.labels, dtype=np.int64)
        apply_at = min(due.tick + delay_ticks, n)
        est[t_prev:apply_at] = adapter.predict_phase(feats[t_prev:apply_at])
        a, c = int(bounds[0]), int(bounds[-1])
        sample = make_sample(
            feats[a : c + 1],
            rec.hip_deg[a : c + 1],
            bounds - a,
            side,
            manifold,
            rec.rate_hz,
            task=task_label,
        )
        result = adapter.update(sample)
        if on_update is not None:
            on_update(due.tick, result)
        t_prev = apply_at
    est[t_prev:] = adapter.predict_phase(feats[t_prev:])
    return est


def scheduled_updates(
    cfg: Config,
    rec: gait.GaitRecording,
    side: int,
    start: int,
    heel_strikes: NDArray[np.int64] | None = None,
    label_strikes: NDArray[np.int64] | None = None,
    interrupts: NDArray[np.int64] | None = None,
) -> list[Due]:
    """The updates of one side of a trial, as the control loop's schedule emits them:
    the heel strikes from sample ``start`` on (the recording's force-plate events, or
    ``heel_strikes``) fed one by one to an :class:`AdaptationSchedule`, each labelled
    at its ``label_strikes`` entry (default: itself). A retrospectively labelled heel
    strike (kinematic) is fed at the tick its label is known, the tick the loop's
    held update leaves. ``interrupts``: ticks where the loop's gate saw the patient stop
    walking; the schedule is interrupted there as the loop's is (no update spans a
    pause)."""
    hs = rec.heel_strike_indices(side) if heel_strikes is None else heel_strikes
    lab = hs if label_strikes is None else np.asarray(label_strikes, dtype=np.int64)
    if len(lab) != len(hs):
        raise ValueError("label_strikes must have one entry per heel strike")
    keep = hs >= start
    schedule = AdaptationSchedule.from_config(cfg.adaptation)
    out = []
    stops = [] if interrupts is None else sorted(int(t) for t in interrupts)
    prev = -1
    for tick, label in zip(hs[keep].tolist(), lab[keep].tolist(), strict=True):
        if any(prev < t <= tick for t in stops):
            schedule.interrupt()
        prev = tick
        due = schedule.heel_strike(int(tick), int(label))
        if due is not None:
            out.append(due)
    return out


def _seed_for(*parts: int) -> int:
    return int(np.random.default_rng(list(parts)).integers(0, 2**31 - 1))


@dataclass
class PreparedCase:
    """One forgetting case of one subject, simulated, with its frozen features."""

    forgetting: str
    trials: list[TrialSpec]
    recs: list[gait.GaitRecording]
    feats: list[list[FloatArray]]  # per trial, per side: (n, channels) frozen features
    strikes: list[list[NDArray[np.int64]]] | None  # per trial, per side (not force plate)
    labels: list[list[NDArray[np.int64]]] | None  # label times of those triggers
    #: Per trial, per side: the ticks where the loop's gate saw the patient stop walking
    #: (its adaptation schedule is interrupted there; none in steady walking).
    interrupts: list[list[NDArray[np.int64]]] = field(default_factory=list)


@dataclass
class PreparedSubject:
    """Everything about one subject that no method changes, computed once.

    The simulated trials and the frozen blocks' features depend on the subject, the
    protocol, the baseline and the heel-strike source only, never on the adaptation
    settings or the method, so one preparation serves every method and every sweep cell
    (an executor ships it once, e.g. through Ray's object store).
    """

    subject: int
    cases: list[PreparedCase]
    latents: dict[str, FloatArray]  # personalization task -> (n, 3) latent of left cycles
    simulated_s: float
    heel_strike_timing: list[dict[str, float]] = field(default_factory=list)


def _interrupts(
    cfg: AssistConfig, rec: gait.GaitRecording, strikes: Sequence[NDArray[np.int64]] | None
) -> list[NDArray[np.int64]]:
    """Where the loop's gate sees each side stop walking (from the hips and the heel
    strikes alone: the walking state does not depend on the estimate)."""
    hs = rec.heel_strike
    if strikes is not None:
        hs = np.zeros((len(rec), 2), dtype=bool)
        for s in range(2):
            hs[strikes[s][strikes[s] < len(rec)], s] = True
    runs = run_gate(cfg, rec.hip_deg, np.full((len(rec), 2), np.nan), hs, rec.rate_hz)
    return [interruptions(r.walking) for r in runs]


def prepare_subject(
    protocol: Protocol,
    baseline: Baseline,
    subject_seed: int,
    heel_strike_source: str = HeelStrikeSource.FORCE_PLATE.value,
    cfg_assist: AssistConfig | None = None,
) -> PreparedSubject:
    """Simulate the protocol's trials of one subject and compute their frozen features,
    and the heel strikes (triggers, label times, their timing error) of its source."""
    cfg_assist = cfg_assist or AssistConfig()
    subject = gait.make_subject(protocol.population, subject_seed, protocol.variability)
    cases: list[PreparedCase] = []
    latents: dict[str, list[FloatArray]] = defaultdict(list)
    simulated = 0.0
    timing_all: list[dict[str, float]] = []
    offsets: tuple[float | None, float | None] = (None, None)
    by_task: dict[str, tuple[float | None, float | None]] = {}
    for case_idx, forgetting in enumerate(protocol.forgetting):
        trials = protocol.case(forgetting)
        recs = [
            zero_recording(
                gait.simulate(
                    subject,
                    [t.segment],
                    seed=_seed_for(subject_seed, case_idx, k),
                    variability=protocol.variability,
                    events=t.events,
                ),
                protocol.zeroing,
                _seed_for(subject_seed, case_idx, k, 0x2E),
            )
            for k, t in enumerate(trials)
        ]
        feats = [
            [stream_features(baseline.models[s], r.hip_deg, s) for s in range(2)] for r in recs
        ]
        simulated += sum(len(r) for r in recs) / gait.RATE_HZ
        if case_idx == 0:
            for t, r in zip(trials, recs, strict=True):
                if t.phase == "personalization":
                    start = round(t.stabilization_s * r.rate_hz)
                    hs = r.heel_strike_indices(0)
                    hs = hs[hs >= start]
                    vec, dur = cycles_of(r.hip_deg, hs, 0, r.rate_hz)
                    latents[t.spec.name].append(baseline.manifold.latent(vec, dur))
        per_recording = None
        if heel_strike_source == KINEMATIC_CALIBRATED:
            # One calibration per task (first visit), kept for both cases.
            for t in trials:
                if t.spec.name not in by_task:
                    by_task[t.spec.name] = calibrate_subject(
                        subject, protocol, subject_seed, t.spec.name
                    )
            per_recording = [by_task[t.spec.name] for t in trials]
        else:
            offsets = (baseline.heel_strike_offset, baseline.heel_strike_offset)
        strikes, labels, timing = heel_strike_labels(
            recs,
            heel_strike_source,
            offsets,
            _seed_for(subject_seed, case_idx),
            per_recording,
            fusion=baseline.contra_fusion,
        )
        timing_all.extend(timing)
        interrupts = [_interrupts(cfg_assist, r, None if strikes is None else strikes[k])
                      for k, r in enumerate(recs)]  # fmt: skip
        cases.append(PreparedCase(forgetting, trials, recs, feats, strikes, labels, interrupts))
    return PreparedSubject(
        subject=subject_seed,
        cases=cases,
        latents={k: np.concatenate(v) for k, v in latents.items()},
        simulated_s=simulated,
        heel_strike_timing=timing_all,
    )


def run_prepared(
    cfg: Config,
    protocol: Protocol,
    baseline: Baseline,
    profiles: TorqueProfiles,
    prepared: PreparedSubject,
    method: str,
    delay_ticks: int = 1,
) -> list[MethodRun]:
    """One method on one prepared subject: one run per forgetting case."""
    if method == "head_lstsq_bound":
        return _run_lstsq_bound(protocol, baseline, profiles, prepared)
    return [
        _run_method(
            cfg,
            protocol,
            baseline,
            profiles,
            case.trials,
            case.recs,
            case.feats,
            method,
            prepared.subject,
            case.forgetting,
            delay_ticks,
            case.strikes,
            case.labels,
            case.interrupts,
        )
        for case in prepared.cases
    ]


def assemble_outcome(
    subject: int,
    latents: dict[str, FloatArray],
    simulated_s: float,
    runs_by_method: dict[str, list[MethodRun]],
    methods: Sequence[str],
    heel_strike_timing: list[dict[str, float]] | None = None,
) -> SubjectOutcome:
    """A subject's outcome from its per-method runs, in the order ``run_subject`` gives."""
    n_cases = len(next(iter(runs_by_method.values()))) if runs_by_method else 0
    runs = [runs_by_method[m][c] for c in range(n_cases) for m in methods]
    return SubjectOutcome(
        subject=subject,
        runs=runs,
        latents=latents,
        simulated_s=simulated_s,
        heel_strike_timing=list(heel_strike_timing or []),
    )


def run_subject(
    cfg: Config,
    protocol: Protocol,
    baseline: Baseline,
    profiles: TorqueProfiles,
    subject_seed: int,
    methods: Sequence[str],
    delay_ticks: int = 1,
    heel_strike_source: str = HeelStrikeSource.FORCE_PLATE.value,
) -> SubjectOutcome:
    prepared = prepare_subject(protocol, baseline, subject_seed, heel_strike_source, cfg.assist)
    by_method = {
        m: run_prepared(cfg, protocol, baseline, profiles, prepared, m, delay_ticks)
        for m in methods
    }
    return assemble_outcome(
        prepared.subject,
        prepared.latents,
        prepared.simulated_s,
        by_method,
        methods,
        prepared.heel_strike_timing,
    )


#: The per-task calibration walk of the first visit: one personalization trial's length
#: (the paper's 30 s) per task, with a footswitch.
CALIBRATION_WALK_S = 30.0


def calibrate_subject(
    subject: gait.Subject, protocol: Protocol, subject_seed: int, task: str | None = None
) -> tuple[float | None, float | None]:
    """Per-side kinematic offset from a short first-visit walk with a footswitch, of
    ``task`` (a protocol task name; None: level ground at the first task's speed).

    The flexion-maximum-to-contact interval is set by patient x side x task (repeat
    donnings of one task differ far less than tasks do), so the clinic stores one per
    task with the subject (app.clinic: ``calibrate_heel_strikes``) and the evaluation
    calibrates each task the same way. The walk is its own simulated trial (own seed
    and donning, zeroed like every donning, never an evaluated one); the reference is
    the footswitch (:class:`FootswitchModel`), not the force plate, so its error is
    inherited as it would be in the clinic.
    """
    if task is None:
        first = protocol.tasks[protocol.personalization[0]]
        seg = gait.Segment("LG", first.speed_mps, CALIBRATION_WALK_S)
        tag = 0
    else:
        spec = protocol.tasks[task]
        seg = gait.Segment(
            spec.task, spec.speed_mps, CALIBRATION_WALK_S, incline_deg=spec.incline_deg
        )
        tag = 1 + list(protocol.tasks).index(task)
    rec = zero_recording(
        gait.simulate(
            subject,
            [seg],
            seed=_seed_for(subject_seed, 0xCA1, tag),
            variability=protocol.variability,
        ),
        protocol.zeroing,
        _seed_for(subject_seed, 0xCA1, tag, 0x2E),
    )
    switch = FootswitchModel()
    out = []
    for s in range(2):
        ref = switch.events(rec.heel_strike_indices(s), len(rec), _seed_for(subject_seed, 0xCA1, s))
        out.append(
            fit_heel_strike_offset([(rec.hip_deg[:, s], ref)], rec.rate_hz)["offset_fraction"]
        )
    return out[0], out[1]


def heel_strike_labels(
    recs: Sequence[gait.GaitRecording],
    source: str,
    offset_fraction: tuple[float | None, float | None],
    seed: int,
    per_recording: Sequence[tuple[float | None, float | None]] | None = None,
    fusion: ContraFusion | None = None,
) -> tuple[
    list[list[NDArray[np.int64]]] | None,
    list[list[NDArray[np.int64]]] | None,
    list[dict[str, float]],
]:
    """Triggers, label times and their timing error for each recording and side.

    ``force-plate``: (None, None, []) - the recording's own heel strikes.
    ``footswitch``: a simulated heel switch per foot (:class:`FootswitchModel`),
    triggers and labels alike. ``kinematic``: the causal hip-encoder detector
    triggers; labels are refined non-causally over the retrospective window and
    shifted by ``offset_fraction`` per side (required): the able-bodied correction
    for ``kinematic``, the patient's own for ``kinematic-calibrated``;
    ``per_recording`` gives each recording its own pair instead (per-task calibration).
    ``fusion`` (``kinematic`` only): the label fuses the flexion maximum with the
    contralateral extension maximum (:func:`refine_heel_strikes`, the function the
    clinic's loop labels with); a per-patient calibration fits the flexion maximum's
    interval alone, so ``kinematic-calibrated`` labels use that alone.
    """
    if source not in EVALUATION_HEEL_STRIKE_NAMES:
        accepted = ", ".join(EVALUATION_HEEL_STRIKE_NAMES)
        raise ValueError(f"unknown heel-strike source {source!r}; accepted: {accepted}")
    if source == HeelStrikeSource.FORCE_PLATE:
        return None, None, []
    offsets = list(per_recording) if per_recording is not None else [offset_fraction] * len(recs)
    if len(offsets) != len(recs):
        raise ValueError("per_recording needs one offset pair per recording")
    if source.startswith("kinematic") and any(None in o for o in offsets):
        raise FileNotFoundError(
            f"--heel-strikes kinematic needs the able-bodied offset correction "
            f"{HEEL_STRIKE_OFFSET_FILE} in the models directory "
            "(controller.research.training.write_heel_strike_offset)"
        )
    switch = FootswitchModel()
    strikes: list[list[NDArray[np.int64]]] = []
    labels: list[list[NDArray[np.int64]]] = []
    timing: list[dict[str, float]] = []
    for k, r in enumerate(recs):
        trig_k, lab_k = [], []
        for s in range(2):
            truth = r.heel_strike_indices(s)
            if source == HeelStrikeSource.FOOTSWITCH:
                trig = lab = switch.events(truth, len(r), _seed_for(seed, k, s))
            else:
                det = detect_heel_strikes(r.hip_deg[:, s], r.rate_hz)
                fused = fusion if source == HeelStrikeSource.KINEMATIC else None
                lab, trig = refine_heel_strikes(
                    r.hip_deg[:, s],
                    det,
                    r.rate_hz,
                    offsets[k][s] or 0.0,
                    contra_deg=None if fused is None else r.hip_deg[:, 1 - s],
                    contra_offset_fraction=None if fused is None else fused.contra_offset_fraction,
                    agree_fraction=0.0 if fused is None else fused.agree_fraction,
                )
            trig_k.append(trig)
            lab_k.append(lab)
            err = timing_error(lab, truth, r.rate_hz)
            stride_ms = (
                float(np.mean(np.diff(truth))) * 1000.0 / r.rate_hz if len(truth) > 1 else np.nan
            )
            entry: dict[str, float] = {k: float(err[k]) for k in TimingError.__annotations__}  # type: ignore[literal-required]
            timing.append({**entry, "stride_ms": stride_ms, "side": float(s)})
        strikes.append(trig_k)
        labels.append(lab_k)
    return strikes, labels, timing


def pool_timing(entries: Sequence[dict[str, float]]) -> dict[str, float] | None:
    """Pooled bias and SD (ms and % of the stride) over trial/side timing entries."""
    rows = [e for e in entries if e["matched"] > 1 and np.isfinite(e["mean_ms"])]
    if not rows:
        return None
    n = np.array([e["matched"] for e in rows], dtype=np.float64)
    out: dict[str, float] = {}
    for unit, scale in (
        ("ms", np.ones(len(rows))),
        ("pct", 100.0 / np.array([e["stride_ms"] for e in rows])),
    ):
        mu = np.array([e["mean_ms"] for e in rows]) * scale
        sd = np.array([e["sd_ms"] for e in rows]) * scale
        grand = float(np.sum(n * mu) / n.sum())
        ss = np.sum((n - 1) * sd**2 + n * (mu - grand) ** 2)
        out[f"mean_{unit}"] = round(grand, 3)
        out[f"sd_{unit}"] = round(float(np.sqrt(ss / (n.sum() - 1))), 3)
        # Between trial/side spread of the bias: the part a constant correction misses.
        out[f"bias_sd_between_{unit}"] = round(float(np.std(mu)), 3)
    for key in ("matched", "missed", "false_positives", "n_true"):
        out[key] = int(sum(e[key] for e in entries))
    return out


def _score(
    trial: TrialSpec,
    rec: gait.GaitRecording,
    est: FloatArray,
    side: int,
    start: int,
    profiles: TorqueProfiles,
) -> tuple[float, float]:
    """(phase RMSE %, torque RMSE N·m) of one side's estimate over the scored window:
    torque against the trial's profile evaluated at the true phase, as in the paper."""
    truth = rec.phase_pct[start:, side]
    spec = trial.spec
    est = est[start:]
    speed: float | FloatArray = spec.speed_mps
    if trial.events:
        # The patient stops (no true phase while standing: those samples are not
        # scored) and the belt speed changes (the profile follows it).
        walking = np.isfinite(truth)
        est, truth = est[walking], truth[walking]
        speed = rec.speed_mps[start:][walking]
    cmd = profiles.torque_nm(spec.task, speed, est)
    ref = profiles.torque_nm(spec.task, speed, truth)
    return phase_rmse_pct(est, truth), float(np.sqrt(np.mean((cmd - ref) ** 2)))


def _run_method(
    cfg: Config,
    protocol: Protocol,
    baseline: Baseline,
    profiles: TorqueProfiles,
    trials: list[TrialSpec],
    recs: list[gait.GaitRecording],
    feats: list[list[FloatArray]],
    method: str,
    subject_seed: int,
    forgetting: str,
    delay_ticks: int,
    strikes: list[list[NDArray[np.int64]]] | None = None,
    labels: list[list[NDArray[np.int64]]] | None = None,
    interrupts: list[list[NDArray[np.int64]]] | None = None,
) -> MethodRun:
    """Stream one forgetting case; testing trials are scored in both test modes.

    Adaptive (the paper's): testing trials keep adapting, from trial to trial.
    Retention: every testing trial is scored with the head the forgetting trial left,
    frozen (a copy of each side's adapter taken before the first testing trial, which
    never updates), so it measures what a method retained, not how fast it re-adapts.
    """
    adapters = []
    for s in range(2):
        w, b = head_numpy(baseline.models[s])
        ad_cfg = replace(cfg.adaptation, seed=_seed_for(subject_seed, s))
        adapters.append(SideAdapter(ad_cfg, w, b, method, s))
    run = MethodRun(method=method, subject=subject_seed, case=forgetting)
    frozen: list[SideAdapter] | None = None
    clock_s = 0.0
    for k, (trial, rec, ft) in enumerate(zip(trials, recs, feats, strict=True)):
        start = round(trial.stabilization_s * rec.rate_hz)
        log = _UpdateLog(run, clock_s, rec.rate_hz, delay_ticks)
        testing = trial.phase == "testing"
        if testing and frozen is None:
            frozen = copy.deepcopy(adapters)
        phase_err, torque_err, ret_phase, ret_torque = [], [], [], []
        estimates: list[FloatArray] = []
        for s in range(2):
            args = (
                ft[s],
                rec,
                s,
                baseline.manifold,
                start,
                cfg,
                trial.spec.name,
                baseline.models[s].rf,
                delay_ticks,
            )
            hs = None if strikes is None else strikes[k][s]
            lab = None if labels is None else labels[k][s]
            stops = None if not interrupts else interrupts[k][s]
            log.side = s
            est = stream_side(adapters[s], *args, log, hs, lab, interrupts=stops)
            estimates.append(est)
            pe, te = _score(trial, rec, est, s, start, profiles)
            phase_err.append(pe)
            torque_err.append(te)
            if frozen is not None and testing:
                kept = stream_side(frozen[s], *args, None, hs, lab, adapt=False)
                pe, te = _score(trial, rec, kept, s, start, profiles)
                ret_phase.append(pe)
                ret_torque.append(te)
        pair = pair_name(protocol.tasks[forgetting], trial.spec) if testing else None
        run.trials.append(
            TrialOutcome(
                trial.phase,
                trial.spec.name,
                pair,
                phase_err,
                torque_err,
                log.updates,
                log.replayed,
                ret_phase if testing else None,
                ret_torque if testing else None,
                log.skipped,
                _event_figures(cfg, trial, rec, estimates, strikes, k, profiles, log.head_changes),
            )
        )
        clock_s += len(rec) / rec.rate_hz
    return run


def _event_figures(
    cfg: Config,
    trial: TrialSpec,
    rec: gait.GaitRecording,
    estimates: list[FloatArray],
    strikes: list[list[NDArray[np.int64]]] | None,
    k: int,
    profiles: TorqueProfiles,
    head_changes: list[list[int]] | None = None,
) -> list[SideFigures] | None:
    """The loop's gate over a trial with events, on this method's estimates (told of
    each new head as the loop tells it)."""
    windows = rec.meta.get("event_windows")
    if not trial.events or not isinstance(windows, list):
        return None
    hs = rec.heel_strike
    if strikes is not None:
        hs = np.zeros((len(rec), 2), dtype=bool)
        for s in range(2):
            hs[strikes[k][s][strikes[k][s] < len(rec)], s] = True
    est = np.stack(estimates, axis=1)
    runs = run_gate(cfg.assist, rec.hip_deg, est, hs, rec.rate_hz, head_changes=head_changes)
    task = trial.spec.task
    return [
        side_figures(
            runs[s],
            est[:, s],
            rec.phase_pct[:, s],
            windows,
            profiles,
            task,
            rec.speed_mps,
            rec.rate_hz,
            s,
        )  # fmt: skip
        for s in range(2)
    ]


def _lstsq_labels(
    rec: gait.GaitRecording, side: int, label_strikes: NDArray[np.int64] | None
) -> FloatArray:
    """The labels an adaptation gets for every sample: the force plate's phase, or the
    backward labels between the heel-strike source's label times."""
    if label_strikes is None:
        return np.asarray(rec.phase_pct[:, side], dtype=np.float64)
    return backward_labels(np.asarray(label_strikes, dtype=np.int64), len(rec))


def _run_lstsq_bound(
    protocol: Protocol, baseline: Baseline, profiles: TorqueProfiles, prepared: PreparedSubject
) -> list[MethodRun]:
    """``head_lstsq_bound``: one head per side fitted on every labelled sample of the
    subject's protocol (both cases, after stabilization), then scored like a method
    (both test modes are the same: it never adapts)."""
    heads = []
    for s in range(2):
        xs, ys = [], []
        for case in prepared.cases:
            for k, (trial, rec) in enumerate(zip(case.trials, case.recs, strict=True)):
                start = round(trial.stabilization_s * rec.rate_hz)
                lab = None if case.labels is None else case.labels[k][s]
                xs.append(case.feats[k][s][start:])
                ys.append(_lstsq_labels(rec, s, lab)[start:])
        x, y = np.concatenate(xs), np.concatenate(ys)
        labelled = np.isfinite(y)
        if not labelled.all():  # a patient who stood has no phase there
            x, y = x[labelled], y[labelled]
        heads.append(fit_head_lstsq(x, y))
    runs = []
    for case in prepared.cases:
        run = MethodRun(method="head_lstsq_bound", subject=prepared.subject, case=case.forgetting)
        for k, (trial, rec) in enumerate(zip(case.trials, case.recs, strict=True)):
            start = round(trial.stabilization_s * rec.rate_hz)
            scores = []
            for s in range(2):
                w, b = heads[s]
                est = phase_from_cos_sin(np.asarray(case.feats[k][s], np.float64) @ w.T + b)
                scores.append(_score(trial, rec, est, s, start, profiles))
            pe, te = [x[0] for x in scores], [x[1] for x in scores]
            testing = trial.phase == "testing"
            pair = pair_name(protocol.tasks[case.forgetting], trial.spec) if testing else None
            run.trials.append(
                TrialOutcome(
                    trial.phase,
                    trial.spec.name,
                    pair,
                    pe,
                    te,
                    0,
                    [],
                    pe if testing else None,
                    te if testing else None,
                )
            )
        runs.append(run)
    return runs


class _UpdateLog:
    """Collects what each update of one trial did (latency, steps, replayed tasks)."""

    def __init__(
        self, run: MethodRun, clock_s: float, rate_hz: float, delay_ticks: int = 1
    ) -> None:
        self.run, self.clock_s, self.rate_hz = run, clock_s, rate_hz
        self.delay_ticks = delay_ticks
        self.updates = 0
        self.skipped = 0
        self.replayed: list[str] = []
        #: Per side: the ticks a new head came into force (what the loop tells its gate).
        self.head_changes: list[list[int]] = [[], []]
        self.side = 0

    def __call__(self, sample_idx: int, result: UpdateResult) -> None:
        if result.skipped:
            self.skipped += 1
            return
        if result.accepted:
            self.head_changes[self.side].append(sample_idx + self.delay_ticks)
        self.updates += 1
        self.run.latency_ms.append(result.latency_ms)
        self.run.steps.append(result.steps)
        self.run.update_time_s.append(self.clock_s + sample_idx / self.rate_hz)
        self.replayed.extend(result.replayed_tasks)
        if not result.accepted:
            self.run.rejected += 1


# --- executors -------------------------------------------------------------------------
@dataclass(frozen=True)
class Study:
    """What every task of one evaluation or sweep shares."""

    protocol: Protocol
    models_dir: Path
    delay_ticks: int = 1
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value
    #: ``[heel_strikes] contralateral_fusion``: kinematic labels fused with the other hip.
    contra_fusion: bool = False
    #: ``[assist]``: the loop's gate, run over every simulated trial (walking state:
    #: where the adaptation schedule is interrupted; on trials with events, the figures).
    assist: AssistConfig = field(default_factory=AssistConfig)

    def prepare(self, baseline: Baseline, subject: int) -> PreparedSubject:
        """One subject's trials, simulated, with everything no method changes."""
        return prepare_subject(self.protocol, baseline, subject, self.heel_strikes, self.assist)


@dataclass(frozen=True)
class MethodTask:
    """One unit of work: one method on one subject under ``configs[cell]``."""

    cell: int
    subject: int
    method: str

    def describe(self) -> str:
        return f"subject {self.subject}, method {self.method}, cell {self.cell}"


@dataclass
class MethodResult:
    task: MethodTask
    runs: list[MethodRun]  # one per forgetting case
    latents: dict[str, FloatArray]  # of the subject (from its preparation)
    simulated_s: float  # of the subject, per method
    heel_strike_timing: list[dict[str, float]] = field(default_factory=list)


class ExecutorError(RuntimeError):
    """A task failed on its retry too; the message names the task."""


class Executor(typing.Protocol):
    """Runs method tasks somewhere (a local process pool, a Ray cluster, ...).

    An executor prepares each subject of ``tasks`` once (``prepare_subject``), runs each
    task with ``run_prepared`` under ``configs[task.cell]`` and yields each result as it
    finishes, in any order. A failed task is retried once; a second failure raises
    ``ExecutorError`` naming it. Method names and ``study.heel_strikes`` are passed
    through unchanged.
    """

    def run(
        self, study: Study, configs: Sequence[Config], tasks: Sequence[MethodTask]
    ) -> Iterator[MethodResult]: ...


def load_profiles(cfg: Config) -> TorqueProfiles:
    return TorqueProfiles.load(
        cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
    )


_WORKER: dict[str, Any] = {}


def _init_worker(study: Study, configs: Sequence[Config]) -> None:
    """Process-pool initializer: one baseline and one set of profiles per config."""
    import torch

    torch.set_num_threads(1)
    _WORKER.update(
        study=study,
        configs=list(configs),
        baseline=Baseline.load(study.models_dir, study.contra_fusion),
        profiles=[load_profiles(c) for c in configs],
    )


def _work(job: tuple[int, tuple[MethodTask, ...]]) -> list[MethodResult]:
    """Every task of one subject: prepared once, then each (config, method) run on it."""
    subject, tasks = job
    w = _WORKER
    study: Study = w["study"]
    prepared = study.prepare(w["baseline"], subject)
    return [
        MethodResult(
            t,
            run_prepared(
                w["configs"][t.cell],
                study.protocol,
                w["baseline"],
                w["profiles"][t.cell],
                prepared,
                t.method,
                study.delay_ticks,
            ),
            prepared.latents,
            prepared.simulated_s,
            prepared.heel_strike_timing,
        )
        for t in tasks
    ]


def subject_seeds(n: int, seed: int) -> list[int]:
    """Subject seeds for ``--subjects n --seed seed``: a different cohort per seed."""
    return [seed * 1000 + i for i in range(n)]


def check_methods(methods: Sequence[str]) -> None:
    for m in methods:
        if m not in EVAL_METHODS:
            raise ValueError(f"unknown method {m!r}; accepted: {', '.join(EVAL_METHODS)}")


def run_protocol(
    cfg: Config,
    protocol: Protocol,
    n_subjects: int,
    seed: int,
    methods: Sequence[str],
    models_dir: Path,
    executor: Executor | None = None,
    delay_ticks: int = 1,
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value,
    on_task: Callable[[MethodResult], None] | None = None,
) -> Iterator[SubjectOutcome]:
    """Yield each subject's outcome once all its methods finished (in any order).

    Work is split per subject x method and handed to ``executor``; without one it runs
    here, in this process, one subject at a time. ``on_task`` sees every finished task
    (for a progress bar).
    """
    check_methods(methods)
    study = Study(
        protocol,
        models_dir,
        delay_ticks,
        heel_strikes,
        contra_fusion=cfg.heel_strikes.contralateral_fusion,
        assist=cfg.assist,
    )
    tasks = [MethodTask(0, s, m) for s in subject_seeds(n_subjects, seed) for m in methods]
    results: Iterator[MethodResult]
    if executor is None:
        _init_worker(study, [cfg])
        by_subject: dict[int, list[MethodTask]] = defaultdict(list)
        for t in tasks:
            by_subject[t.subject].append(t)
        results = (r for s, ts in by_subject.items() for r in _work((s, tuple(ts))))
    else:
        results = executor.run(study, [cfg], tasks)
    pending: dict[int, dict[str, MethodResult]] = defaultdict(dict)
    for res in results:
        if on_task is not None:
            on_task(res)
        got = pending[res.task.subject]
        got[res.task.method] = res
        if len(got) == len(methods):
            del pending[res.task.subject]
            first = next(iter(got.values()))
            yield assemble_outcome(
                res.task.subject,
                first.latents,
                first.simulated_s,
                {m: r.runs for m, r in got.items()},
                methods,
                first.heel_strike_timing,
            )


def _pairs_of(runs: list[MethodRun], retention: bool) -> dict[str, Any]:
    """Per forgetting-testing pair: mean over subjects of each subject's mean over its
    testing trials and limbs, in one test mode."""
    by_subject_pair: dict[str, dict[int, list[tuple[float, float]]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in runs:
        for t in r.trials:
            if t.phase != "testing" or t.pair is None:
                continue
            if retention:
                if t.retention_phase_rmse_pct is None or t.retention_torque_rmse_nm is None:
                    continue
                phase, torque = t.retention_phase_rmse_pct, t.retention_torque_rmse_nm
            else:
                phase, torque = t.phase_rmse_pct, t.torque_rmse_nm
            for pe, te in zip(phase, torque, strict=True):
                by_subject_pair[t.pair][r.subject].append((te, pe))
    pairs = {}
    for pair, subj in by_subject_pair.items():
        per_subject = {s: np.mean(v, axis=0) for s, v in subj.items()}
        arr = np.array(list(per_subject.values()))
        pairs[pair] = {
            "torque_rmse_nm": round(float(arr[:, 0].mean()), 4),
            "phase_rmse_pct": round(float(arr[:, 1].mean()), 4),
            "per_subject_torque_rmse_nm": {
                str(s): round(float(v[0]), 4) for s, v in per_subject.items()
            },
            "per_subject_phase_rmse_pct": {
                str(s): round(float(v[1]), 4) for s, v in per_subject.items()
            },
        }
    return {k: pairs[k] for k in sorted(pairs, key=_pair_order)}


def _mode_figures(pairs: dict[str, Any]) -> dict[str, Any]:
    return {
        "torque_rmse_nm": round(float(np.mean([p["torque_rmse_nm"] for p in pairs.values()])), 4),
        "phase_rmse_pct": round(float(np.mean([p["phase_rmse_pct"] for p in pairs.values()])), 4),
        "pairs": pairs,
    }


def summarise(
    outcomes: list[SubjectOutcome], methods: Sequence[str], protocol: Protocol
) -> dict[str, Any]:
    """The results.json ``methods`` section: per method the adaptive test's figures
    (top level, as the paper), the retention test's (``retention``), the Adam steps per
    trained update (``steps_per_update``) and the updates the gate skipped."""
    outcomes = sorted(outcomes, key=lambda o: o.subject)
    out: dict[str, Any] = {}
    for method in methods:
        runs = [r for o in outcomes for r in o.runs if r.method == method]
        personal: dict[str, list[float]] = defaultdict(list)
        for r in runs:
            for t in r.trials:
                if t.phase == "personalization":
                    personal[t.task].append(float(np.mean(t.phase_rmse_pct)))
        lat = np.array([x for r in runs for x in r.latency_ms])
        steps = [x for r in runs for x in r.steps]
        skipped = int(sum(t.skipped for r in runs for t in r.trials))
        out[method] = {
            **_mode_figures(_pairs_of(runs, retention=False)),
            "retention": _mode_figures(_pairs_of(runs, retention=True)),
            "personalization_phase_rmse_pct": [
                round(float(np.mean(personal[name])), 4) for name in protocol.personalization
            ],
            "personalization_tasks": list(protocol.personalization),
            "update_latency_ms": {
                "p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
                "max": round(float(lat.max()), 3) if lat.size else None,
            },
            "updates": int(lat.size),
            "skipped_updates": skipped,
            "steps_per_update": round(float(np.mean(steps)), 2) if steps else None,
            "rejected_updates": int(sum(r.rejected for r in runs)),
        }
    return out


def summarise_event_figures(
    outcomes: list[SubjectOutcome], methods: Sequence[str]
) -> dict[str, Any] | None:
    """The results.json ``events`` section: per method, the gate's figures over every
    trial with events (controller/research/events.py), and the mean confidence in steady
    walking by the trial's place in the protocol (how it rises as the head personalizes).
    None for a protocol without events."""
    out: dict[str, Any] = {}
    for method in methods:
        runs = [r for o in outcomes for r in o.runs if r.method == method]
        figures = [f for r in runs for t in r.trials if t.events for f in t.events]
        if not figures:
            continue
        n_trials = max(len(r.trials) for r in runs)
        by_trial: list[float | None] = []
        for i in range(n_trials):
            conf = [
                f.confidence
                for r in runs
                if i < len(r.trials) and r.trials[i].events
                for f in r.trials[i].events or []
                if f.confidence is not None
            ]
            by_trial.append(float(np.mean(conf)) if conf else None)
        out[method] = summarise_events(figures, by_trial)
    return out or None


def _pair_order(name: str) -> int:
    return PAIR_NAMES.index(name)


def improvement(
    methods: dict[str, Any],
    ours: str = "manifold_replay",
    base: str = "no_replay",
    retention: bool = False,
) -> dict[str, float] | None:
    """Reduction (%) of ``ours`` against ``base``, in the adaptive or retention test."""
    if ours not in methods or base not in methods:
        return None
    if retention:
        methods = {k: v["retention"] for k, v in methods.items()}
    return {
        "torque_rmse": round(
            100.0 * (1.0 - methods[ours]["torque_rmse_nm"] / methods[base]["torque_rmse_nm"]), 2
        ),
        "phase_rmse": round(
            100.0 * (1.0 - methods[ours]["phase_rmse_pct"] / methods[base]["phase_rmse_pct"]), 2
        ),
    }
