"""The control loop against a scripted exoskeleton: estimation, handover, safety."""

from __future__ import annotations

import math
import os
import queue
import threading
from dataclasses import replace

import numpy as np
import pytest

from controller.control.loop import ControlLoop, LoopSpec
from controller.control.safety import TorqueGuard
from controller.control.torque import TorqueProfiles
from controller.core.config import REPO_ROOT, load_config
from controller.core.messages import (
    TELEMETRY_DTYPE,
    AdaptationJob,
    Reading,
    Shutdown,
    TelemetryBatch,
)
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.estimator.tcn import TCN
from controller.runtime.adaptation_process import serve_adaptation
from controller.sim import gait

MODELS = REPO_ROOT / "configs" / "models"


class ScriptedExo:
    """Plays a simulated recording sample by sample; records what it was sent."""

    def __init__(self, rec: gait.GaitRecording, corrupt: dict[int, float] | None = None) -> None:
        self.rec, self.k, self.sent = rec, 0, []
        self.corrupt = corrupt or {}

    def read(self) -> Reading:
        k = min(self.k, len(self.rec) - 1)
        self.k += 1
        hip = (float(self.rec.hip_deg[k, 0]), float(self.rec.hip_deg[k, 1]))
        if k in self.corrupt:
            hip = (self.corrupt[k], hip[1])
        return Reading(
            hip,
            (0.0, 0.0),
            tuple(bool(x) for x in self.rec.heel_strike[k]),
            (float(self.rec.phase_pct[k, 0]), float(self.rec.phase_pct[k, 1])),
        )

    def send(self, torque_nm: tuple[float, float]) -> None:
        self.sent.append(torque_nm)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


@pytest.fixture(scope="module")
def models() -> list[TCN]:
    return [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]


def _loop(
    rec: gait.GaitRecording, models: list[TCN], exo: ScriptedExo, **kw: object
) -> ControlLoop:
    cfg = kw.pop("cfg", None) or load_config()  # type: ignore[assignment]
    profiles = TorqueProfiles.load(
        cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
    )
    clock = FakeClock()
    keys = (
        "assist",
        "assist_gating",
        "zero_offsets_deg",
        "heel_strikes",
        "label_offset_fraction",
        "label_contra_fusion",
    )
    spec_kw = {k: kw.pop(k) for k in keys if k in kw}
    trial = {
        k: spec_kw.pop(k)
        for k in ("adapt", "assist", "heel_strikes", "assist_gating")
        if k in spec_kw
    }
    trial["heel_strikes"] = HeelStrikeSource.parse(str(trial.get("heel_strikes", "force-plate")))
    spec = LoopSpec(
        TrialSpec(Task.LG, 0.6, **trial),  # type: ignore[arg-type]
        len(rec) / 100.0,
        task_label="LG slow",
        **spec_kw,  # type: ignore[arg-type]
    )
    return ControlLoop(cfg, spec, exo, models, profiles, clock=clock, sleep=clock.sleep, **kw)  # type: ignore[arg-type]


def test_loop_adapts_through_the_worker_and_phase_error_falls(models: list[TCN]) -> None:
    cfg = load_config()
    rec = gait.simulate(gait.make_subject("hemiplegic", 11), [gait.Segment("LG", 0.6, 60)], 3)
    jobs: queue.Queue = queue.Queue(maxsize=8)
    results: queue.Queue = queue.Queue()
    control: queue.Queue = queue.Queue()
    replies: queue.Queue = queue.Queue()
    worker = threading.Thread(
        target=serve_adaptation,
        args=(cfg, control, jobs, results, replies, os.getppid()),
    )
    worker.start()
    replies.get(timeout=60)  # Ready
    exo = ScriptedExo(rec)
    loop = _loop(rec, models, exo, adapt_jobs=jobs, adapt_results=results)
    # Step by hand so the worker has time to answer between ticks (a real loop sleeps).
    try:
        for _ in range(len(rec)):
            loop.step(0.0)
            while not jobs.empty():
                threading.Event().wait(0.001)
            threading.Event().wait(0.0)
    finally:
        control.put(Shutdown())
        worker.join(5)
    s = loop.summary()
    hs = rec.heel_strike.sum(axis=0)
    assert s["heel_strikes"] == {"left": hs[0], "right": hs[1]}
    assert s["adaptation"]["updates"] >= (hs.sum() // 3) - 4
    assert s["phase_vs_truth"]["late_rmse_pct"] < s["phase_vs_truth"]["early_rmse_pct"]
    # Every update's stages were stamped; without the runtime's relay its hops are not.
    stages = s["adaptation"]["stages_ms"]
    n = s["adaptation"]["updates"]
    for name in ("trigger", "to_adaptation", "features", "ranking", "solve", "pack", "apply"):
        assert stages[name]["n"] == n, name
    assert stages["to_link"]["n"] == stages["hand_back"]["n"] == 0
    assert stages["solve"]["p50"] > 0.0
    assert s["max_abs_torque_nm"] <= cfg.control.torque_limit_nm


def test_timed_run_counts_ticks_and_reports_the_summary(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("able-bodied", 1), [gait.Segment("LG", 0.6, 5)], 1)
    exo = ScriptedExo(rec)
    loop = _loop(rec, models, exo)
    s = loop.run(threading.Event())
    assert s["loop"]["ticks"] == 500 and s["loop"]["missed_deadlines"] == 0
    assert s["loop"]["period_jitter_p99_ms"] == pytest.approx(0.0, abs=1e-6)  # fake clock
    assert exo.sent[-1] == (0.0, 0.0)  # ends at zero torque
    assert s["fault"] is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, 500.0])
def test_bad_encoder_values_never_reach_the_torque(models: list[TCN], bad: float) -> None:
    rec = gait.simulate(gait.make_subject("able-bodied", 2), [gait.Segment("LG", 1.0, 8)], 2)
    corrupt = dict.fromkeys(range(400, 420), bad)  # 0.2 s of garbage on the left encoder
    exo = ScriptedExo(rec, corrupt)
    loop = _loop(rec, models, exo)
    s = loop.run(threading.Event())
    sent = np.array(exo.sent)
    assert np.all(np.isfinite(sent)) and np.max(np.abs(sent)) <= 15.0
    # During the garbage the left torque fades towards zero; it recovers afterwards.
    assert abs(sent[419, 0]) < abs(sent[399, 0]) or abs(sent[399, 0]) < 0.5
    assert s["fault"] is None and sum(s["inputs"]["left"].values()) == len(rec)


def test_persistent_bad_input_latches_a_fault_and_zero_torque(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("able-bodied", 3), [gait.Segment("LG", 1.0, 8)], 2)
    exo = ScriptedExo(rec, dict.fromkeys(range(300, 800), math.nan))
    loop = _loop(rec, models, exo)
    s = loop.run(threading.Event())
    assert s["fault"] and "left encoder" in s["fault"]
    assert exo.sent[-1] == (0.0, 0.0) and s["loop"]["ticks"] < 800


def test_torque_guard_clamps_slews_and_zeroes_on_fault() -> None:
    g = TorqueGuard(limit_nm=10.0, slew_nm_per_s=200.0, rate_hz=100.0, fade_s=0.0)
    outs = [g(50.0, True) for _ in range(10)]
    assert outs[0] == pytest.approx(2.0) and max(outs) == pytest.approx(10.0)
    assert all(b - a <= 2.0 + 1e-9 for a, b in zip(outs, outs[1:], strict=False))
    g.latch_fault()
    assert g(5.0, True) == 0.0 and g(5.0, True) == 0.0
    assert g(float("nan"), True) == 0.0


def test_window_history_is_exact() -> None:
    from controller.control.loop import _History

    h = _History(10)
    for i in range(25):
        h.append(float(i), -float(i))
    assert h.window(15, 24)[:, 0].tolist() == list(map(float, range(15, 25)))
    assert h.window(10, 20) is None and h.window(20, 25) is None


def test_short_gaps_in_the_handover_window_are_bridged_long_ones_are_not() -> None:
    from controller.control.loop import fill_short_gaps

    w = np.column_stack([np.arange(30.0), np.arange(30.0)])
    w[5:8, 0] = np.nan  # 3 samples: bridged
    w[10:25, 1] = np.nan  # 15 samples: too long
    out = fill_short_gaps(w, max_gap=10)
    np.testing.assert_allclose(out[:, 0], np.arange(30.0))
    assert np.isnan(out[10:25, 1]).all() and np.isfinite(out[:10, 1]).all()


class _SetAfter:
    """An event that becomes set after ``n`` checks (an E-STOP pressed mid-trial)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def is_set(self) -> bool:
        self.n -= 1
        return self.n < 0


def test_transparent_trial_commands_no_torque_but_estimates(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("hemiplegic", 4), [gait.Segment("LG", 0.6, 6)], 4)
    exo = ScriptedExo(rec)
    loop = _loop(rec, models, exo, assist=False)
    s = loop.run(threading.Event())
    assert np.all(np.array(exo.sent) == 0.0)
    assert s["max_abs_torque_nm"] == 0.0
    assert s["phase_vs_truth"]["late_rmse_pct"] < 25.0  # the estimator ran all along


def test_zero_offsets_are_subtracted_before_the_estimator(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("able-bodied", 5), [gait.Segment("LG", 1.0, 4)], 5)
    plain, shifted = ScriptedExo(rec), ScriptedExo(rec)
    a = _loop(rec, models, plain)
    b = _loop(rec, models, shifted, zero_offsets_deg=(30.0, -20.0))
    hist_a, hist_b = [], []
    for _ in range(200):
        a.step(0.0)
        b.step(0.0)
        hist_a.append(a.history.buf[(a.history.count - 1) % a.history.capacity].copy())
        hist_b.append(b.history.buf[(b.history.count - 1) % b.history.capacity].copy())
    np.testing.assert_allclose(np.array(hist_a) - np.array(hist_b), [[30.0, -20.0]] * 200)
    assert a.phase != b.phase  # the estimator saw different angles


def test_estop_during_the_stop_fade_zeroes_at_once(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("hemiplegic", 6), [gait.Segment("LG", 0.6, 10)], 6)
    cfg = load_config()
    # A slow slew makes the stop's fade last many ticks, so an E-STOP lands inside it.
    cfg = replace(cfg, control=replace(cfg.control, slew_limit_nm_per_s=20.0))
    exo = ScriptedExo(rec)
    stop = _SetAfter(300)  # stop after 3 s of walking
    # The loop checks the E-STOP once per tick (300) and then once per fade step.
    # Assisting from the start: the gate's start-up hold is test_assist.py's business.
    loop = _loop(rec, models, exo, estop=_SetAfter(303), cfg=cfg, assist_gating=False)
    loop.run(stop)
    assert exo.sent[0] == (0.0, 0.0)  # the zero command a period before the first tick
    sent = np.abs(np.array(exo.sent[1:]))  # one per tick
    assert sent[299].max() > 0.5  # it was assisting when the stop came
    fade = sent[300:]
    assert fade[2].max() > 0.0  # still fading when the E-STOP came ...
    assert fade[3].max() == 0.0 and fade[-1].max() == 0.0  # ... then zero at once
    assert loop.fault == "e-stop"


def test_telemetry_is_named_rows_and_the_first_tick_is_reported(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("hemiplegic", 7), [gait.Segment("LG", 0.6, 2)], 7)
    tele: queue.Queue = queue.Queue()
    ticks: list[float] = []
    loop = _loop(rec, models, ScriptedExo(rec), telemetry=tele, on_first_tick=ticks.append)
    loop.run(threading.Event())
    # One period after the fake clock's start (the zero command a period before the first
    # tick makes its first reading fresh): reported once.
    assert ticks == [100.01]
    batches = [tele.get_nowait() for _ in range(tele.qsize())]
    assert all(isinstance(b, TelemetryBatch) for b in batches) and len(batches) == 40
    rows = np.concatenate([b.samples for b in batches])
    assert rows.dtype == TELEMETRY_DTYPE and len(rows) == 200
    np.testing.assert_allclose(rows["hip_left_deg"], rec.hip_deg[:200, 0])
    np.testing.assert_allclose(rows["truth_right_pct"], rec.phase_pct[:200, 1])


def _kinematic_jobs(
    rec: gait.GaitRecording, models: list[TCN], **spec: object
) -> list[AdaptationJob]:
    """Every adaptation job a loop with the kinematic detector sends over ``rec``."""
    from controller.control.gait_events import KinematicHeelStrikeDetector

    jobs: queue.Queue = queue.Queue()
    loop = _loop(
        rec,
        models,
        ScriptedExo(rec),
        adapt_jobs=jobs,
        detectors=[KinematicHeelStrikeDetector(100.0) for _ in range(2)],
        heel_strikes="kinematic",
        **spec,
    )
    for _ in range(len(rec)):
        loop.step(0.0)
    return [jobs.get_nowait() for _ in range(jobs.qsize())]


def test_kinematic_labels_are_refined_backwards_once_known(models: list[TCN]) -> None:
    from controller.control.gait_events import load_heel_strike_offset

    rec = gait.simulate(gait.make_subject("hemiplegic", 8), [gait.Segment("LG", 1.0, 40)], 8)
    offset = load_heel_strike_offset(MODELS / "heel_strike_offset.json")
    labels: dict[bool, list[tuple[int, int]]] = {}
    for refine in (False, True):
        sent = _kinematic_jobs(rec, models, label_offset_fraction=offset if refine else None)
        assert len(sent) >= 8
        labels[refine] = [(j.side, j.first_tick + h) for j in sent for h in j.heel_strikes]
        for job in sent:
            truth = rec.heel_strike_indices(job.side)
            for h in job.heel_strikes:
                label = job.first_tick + h
                assert np.min(np.abs(truth - label)) <= 15  # within 150 ms of contact
            if refine:  # a job leaves only once its last label has passed
                assert job.tick >= job.first_tick + job.heel_strikes[-1]
    # The refinement moved labels off the causal detections (backward, non-causal timing).
    assert labels[True] != labels[False]


def test_kinematic_labels_in_the_loop_are_fused_with_the_other_hip(
    models: list[TCN], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loop labels with the evaluation's function and the other hip's samples: every
    refinement gets the contralateral window once the fusion is set (none without), the
    labels move, and a job leaves only once its last label's samples have passed."""
    import controller.control.loop as loop_module
    from controller.control.gait_events import load_contra_fusion, load_heel_strike_offset

    rec = gait.simulate(gait.make_subject("able-bodied", 1003), [gait.Segment("LG", 1.0, 40)], 4)
    offset = load_heel_strike_offset(MODELS / "heel_strike_offset.json")
    fusion = load_contra_fusion(MODELS / "heel_strike_offset.json")
    assert fusion is not None
    calls: list[bool] = []
    real = loop_module.refine_heel_strikes

    def spy(*args: object, **kwargs: object) -> object:
        calls.append(kwargs.get("contra_deg") is not None)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(loop_module, "refine_heel_strikes", spy)
    sent = {}
    for fused in (False, True):
        sent[fused] = _kinematic_jobs(
            rec,
            models,
            label_offset_fraction=offset,
            label_contra_fusion=fusion if fused else None,
        )
        assert len(sent[fused]) >= 8
        assert calls and all(c == fused for c in calls)
        calls.clear()
    for job in sent[True]:
        truth = rec.heel_strike_indices(job.side)
        labels = [job.first_tick + h for h in job.heel_strikes]
        assert job.tick >= labels[-1]  # sent only once its last label has passed
        assert all(np.min(np.abs(truth - t)) <= 15 for t in labels)
    fused_labels = [(j.side, j.first_tick + h) for j in sent[True] for h in j.heel_strikes]
    plain_labels = [(j.side, j.first_tick + h) for j in sent[False] for h in j.heel_strikes]
    assert fused_labels != plain_labels


def test_jobs_carry_the_streaming_features_equal_to_a_recomputation(models: list[TCN]) -> None:
    from controller.estimator.frozen import load_frozen_models, stream_features

    frozen = load_frozen_models(MODELS)
    rec = gait.simulate(gait.make_subject("hemiplegic", 9), [gait.Segment("LG", 1.0, 20)], 9)
    jobs: queue.Queue = queue.Queue()
    loop = _loop(rec, frozen, ScriptedExo(rec), adapt_jobs=jobs)  # type: ignore[arg-type]
    for _ in range(len(rec)):
        loop.step(0.0)
    sent = [jobs.get_nowait() for _ in range(jobs.qsize())]
    assert len(sent) >= 4
    for job in sent:
        assert job.features is not None and job.features.dtype == np.float32
        again = stream_features(frozen[job.side], job.hip_deg, job.side)
        np.testing.assert_allclose(job.features, again, rtol=1e-5, atol=1e-5)


def test_a_window_with_a_bad_sample_is_sent_without_features(models: list[TCN]) -> None:
    rec = gait.simulate(gait.make_subject("hemiplegic", 10), [gait.Segment("LG", 1.0, 20)], 10)
    jobs: queue.Queue = queue.Queue()
    # One sample of garbage: the estimator is not fed that tick, the history bridges it.
    loop = _loop(rec, models, ScriptedExo(rec, {1000: math.nan}), adapt_jobs=jobs)
    for _ in range(len(rec)):
        loop.step(0.0)
    sent = [jobs.get_nowait() for _ in range(jobs.qsize())]
    spans = [(j.first_tick, j.first_tick + len(j.hip_deg)) for j in sent]
    covering = [j for j, (a, b) in zip(sent, spans, strict=True) if a <= 1000 < b]
    assert covering and all(j.features is None for j in covering)
    assert any(j.features is not None for j in sent)


def test_an_earlier_trials_update_is_not_applied(models: list[TCN]) -> None:
    from controller.core.messages import HeadUpdate

    rec = gait.simulate(gait.make_subject("hemiplegic", 2), [gait.Segment("LG", 0.6, 2)], 2)
    results: queue.Queue = queue.Queue()
    exo = ScriptedExo(rec)
    loop = _loop(rec, models, exo, adapt_jobs=queue.Queue(), adapt_results=results)
    w, b = loop.estimators[0].w_head.copy(), loop.estimators[0].b_head.copy()
    for trial_id in (loop.spec.trial_id + 1, loop.spec.trial_id):
        results.put(
            HeadUpdate(
                0,
                w + 1.0,
                b,
                0,
                0.0,
                True,
                1.0,
                0,
                None,
                (0.0, 0.0, 0.0),
                (),
                0.0,
                trial_id=trial_id,
            )  # fmt: skip
        )
    loop.step(0.0)
    assert loop.updates == 1  # only this trial's
    np.testing.assert_allclose(loop.estimators[0].w_head, w + 1.0)
