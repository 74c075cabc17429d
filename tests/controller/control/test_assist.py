"""The assist gate: no torque while the patient stands, less while unsure, back after
confident strides; the torque guard fades to its scale and never beyond the limit."""

from __future__ import annotations

import numpy as np
import pytest

from controller.control.assist import AssistGate, AssistState
from controller.control.safety import TorqueGuard
from controller.core.config import AssistConfig, load_config
from controller.core.events import TrialEvent
from controller.research.evaluation import zero_recording
from controller.research.events import run_gate
from controller.research.protocol import Zeroing
from controller.sim import gait

CFG = load_config()
RATE = 100.0


def _rec(*events: TrialEvent, subject: int = 3, seconds: float = 40.0) -> gait.GaitRecording:
    rec = gait.simulate(
        gait.make_subject("hemiplegic", subject),
        [gait.Segment("LG", 1.0, seconds)],
        seed=subject + 1,
        events=events,
    )
    return zero_recording(rec, Zeroing(True), subject)


def _truth_estimate(rec: gait.GaitRecording, bias: float = 0.0) -> np.ndarray:
    """A good estimate: the true phase (held where it is undefined), with a bias."""
    est = np.mod(rec.phase_pct + bias, 100.0)
    for s in range(2):
        col = est[:, s]
        bad = ~np.isfinite(col)
        idx = np.where(~bad, np.arange(len(col)), 0)
        np.maximum.accumulate(idx, out=idx)
        est[:, s] = col[idx]
    return est


def test_a_patient_who_stops_gets_no_torque_from_half_a_second_after_the_last_step() -> None:
    rec = _rec(TrialEvent(15.0, "stop"), TrialEvent(25.0, "walk"))
    runs = run_gate(CFG.assist, rec.hip_deg, _truth_estimate(rec), rec.heel_strike, RATE)
    (win,) = rec.meta["event_windows"]
    last, resume = win["last_heel_strike"], win["resume"]
    for r in runs:
        assert r.scale[last + 50 : resume].max() == 0.0
        assert not r.walking[last + 50 : resume].any()
        assert r.scale[1000:1400].min() == pytest.approx(1.0)  # assisting before
        assert r.scale[-300:].min() == pytest.approx(1.0)  # and again after
        back = np.flatnonzero(r.scale[resume:] > 0.95)[0] / RATE
        assert back < 8.0  # two confident strides and the fade-in


def test_steady_walking_is_never_held_with_a_biased_but_consistent_estimate() -> None:
    rec = _rec(seconds=300.0, subject=5)
    est = _truth_estimate(rec, bias=12.0)  # the baseline's offset on hemiplegic gait
    noise = np.random.default_rng(0).normal(0.0, 2.0, est.shape)
    runs = run_gate(CFG.assist, rec.hip_deg, np.mod(est + noise, 100.0), rec.heel_strike, RATE)
    for r in runs:
        settled = r.assisting[800:]
        assert settled.all(), f"held {np.count_nonzero(~settled)} ticks of steady walking"


def test_an_estimate_that_loses_the_gait_is_held_low_until_two_confident_strides() -> None:
    rec = _rec(seconds=30.0)
    est = _truth_estimate(rec)
    k = 1500
    est[k : k + 40, 0] = np.mod(est[k : k + 40, 0] + 45.0, 100.0)  # lost for 0.4 s
    gate = AssistGate(CFG.assist, RATE)
    states = []
    for i in range(len(rec)):
        gate.update(
            i,
            (float(rec.hip_deg[i, 0]), float(rec.hip_deg[i, 1])),
            (float(est[i, 0]), float(est[i, 1])),
            (bool(rec.heel_strike[i, 0]), bool(rec.heel_strike[i, 1])),
        )
        states.append(gate.sides[0].state)
    assert states[k - 10] is AssistState.ASSISTING
    assert AssistState.UNSURE in states[k : k + 40]
    assert states[-1] is AssistState.ASSISTING
    assert gate.sides[1].state is AssistState.ASSISTING  # the other side kept assisting


def test_heel_strikes_while_the_hips_are_still_are_not_steps() -> None:
    rec = _rec(TrialEvent(10.0, "stop"), seconds=20.0)
    gate = AssistGate(CFG.assist, RATE)
    steps_while_still = 0
    for i in range(len(rec)):
        _, steps = gate.update(
            i,
            (float(rec.hip_deg[i, 0]), float(rec.hip_deg[i, 1])),
            (0.0, 0.0),
            (True, True),  # a heel switch chattering under a standing patient
        )
        steps_while_still += gate.still and any(steps)
    assert gate.still
    assert steps_while_still == 0


def test_gating_off_assists_whatever_the_patient_does() -> None:
    rec = _rec(TrialEvent(15.0, "stop"), TrialEvent(25.0, "walk"))
    off = AssistConfig(enabled=False)
    for r in run_gate(off, rec.hip_deg, _truth_estimate(rec), rec.heel_strike, RATE):
        assert r.scale.min() == 1.0


def test_the_guard_fades_to_the_assist_scale_and_never_beyond_the_limit() -> None:
    guard = TorqueGuard(10.0, 400.0, RATE, assist_fade_out_s=0.15, assist_fade_in_s=0.5)
    out = [guard(50.0, True, 1.0) for _ in range(100)]
    assert max(abs(x) for x in out) == pytest.approx(10.0)  # clamped to the limit
    down = [guard(50.0, True, 0.0) for _ in range(20)]
    assert down[14] == pytest.approx(0.0, abs=1e-9)  # zero within fade_out_s
    assert all(abs(b) <= abs(a) + 1e-12 for a, b in zip(down, down[1:], strict=False))
    up = [guard(8.0, True, 1.0) for _ in range(60)]
    steps = np.diff([0.0, *up])
    assert steps.max() <= 8.0 / 50 + 1e-9  # faded in over 0.5 s, no step
    assert up[-1] == pytest.approx(8.0)


def test_the_speed_a_clinician_sets_mid_trial_scales_the_torque_and_is_recorded() -> None:
    """A belt speed changed during a trial: the profile follows it from the next tick (a
    stale speed would assist a faster walk with a slower walk's torque), and the change
    is in the summary with its time."""
    import dataclasses
    from types import SimpleNamespace

    from controller.estimator.tcn import TCN
    from tests.controller.control.test_loop import MODELS, ScriptedExo, _loop

    models = [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]
    rec = gait.simulate(gait.make_subject("hemiplegic", 3), [gait.Segment("LG", 0.6, 24)], 4)
    cfg = dataclasses.replace(CFG, assist=AssistConfig(enabled=False))
    speed = SimpleNamespace(value=0.6)
    loop = _loop(rec, models, ScriptedExo(rec), cfg=cfg, speed=speed)
    asked = []
    for k in range(len(rec)):
        if k == 1200:
            speed.value = 1.2
        loop.step(k / RATE)
        asked.append(loop._requested)
    a = np.asarray(asked)
    before = np.sqrt(np.mean(a[300:1200] ** 2))
    after = np.sqrt(np.mean(a[1500:] ** 2))
    assert after / before == pytest.approx(2.0, rel=0.2)
    changes = loop.summary()["assist"]["speed_changes"]
    assert changes == [{"t_s": 12.0, "speed_mps": 1.2}]
