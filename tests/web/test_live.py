"""The dashboard's pure parts: live data (telemetry in, plot arrays out), scene points,
and the readable sentences of the actions. No viser, no browser, no processes."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from app.clinic import RuntimeUnavailable
from app.db import crud
from controller.core.config import ClinicConfig
from controller.core.messages import (
    TELEMETRY_DTYPE,
    BinInfo,
    LoopHealth,
    TelemetryBatch,
    UpdateReport,
)
from controller.core.spec import TrialSpec, TrialSpecError
from web.dashboard import live
from web.dashboard.actions import (
    Actions,
    Refused,
    check_trial,
    limits_text,
    readable,
)
from web.dashboard.scene import SIDE_OFFSET_X, scene_points

LOOP = LoopHealth(ticks=0, missed_deadlines=0, period_ms=10.0, compute_ms=1.0,
                  jitter_p99_ms=0.1, updates=0)  # fmt: skip


def _samples(t: np.ndarray, truth: bool = True) -> np.ndarray:
    s = np.zeros(len(t), dtype=TELEMETRY_DTYPE)
    s["t_s"] = t
    s["phase_left_pct"] = (t * 100.0) % 100.0
    s["phase_right_pct"] = (t * 100.0 + 50.0) % 100.0
    s["truth_left_pct"] = (t * 100.0 + 1.0) % 100.0 if truth else math.nan
    s["truth_right_pct"] = (t * 100.0 + 49.0) % 100.0 if truth else math.nan
    s["torque_left_nm"] = 2.0
    s["torque_right_nm"] = -1.0
    return s


def _batch(t0: float, n: int = 5, **kw: Any) -> TelemetryBatch:
    return TelemetryBatch(trial_id=1, samples=_samples(t0 + np.arange(n) / 100.0), loop=LOOP, **kw)


def _reference(task: str, speed: float, phase: np.ndarray) -> np.ndarray:
    assert task == "LG" and speed == 1.0
    return np.full(len(phase), 1.5)


def test_live_actions_and_scene_do_not_import_viser() -> None:
    code = (
        "import sys, web.dashboard.live, web.dashboard.actions, web.dashboard.scene; "
        "assert 'viser' not in sys.modules, 'viser imported'; "
        "assert 'web.dashboard.page' not in sys.modules, 'page imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_ingest_keeps_new_samples_once_and_only_the_window() -> None:
    buf = live.LiveBuffers(trial_id=1, window_s=1.0)
    assert not buf.ingest([_batch(0.0), _batch(0.0)])  # the same batch twice
    assert len(buf.samples) == 5
    for k in range(1, 40):
        buf.ingest([_batch(k * 0.05)])
    t = buf.samples["t_s"]
    assert np.all(np.diff(t) > 0)  # no duplicates, in order
    assert t[-1] - t[0] <= 1.0 + 1e-9 and t[-1] == pytest.approx(39 * 0.05 + 0.04)


def test_ingest_records_updates_per_leg_and_marks_the_scene() -> None:
    bins = (BinInfo(key=(1, 2, 3), latent=(8.0, 16.0, 0.3), rmse_pct=5.0),)
    up = UpdateReport(side="right", latency_ms=1500.0, t_s=0.02, bins=1, replayed=("1,2,3",),
                      bin_table=bins, key=(1, 2, 3), current_latent=(8.0, 16.0, 0.3))  # fmt: skip
    buf = live.LiveBuffers(trial_id=1)
    assert buf.ingest([_batch(0.0, updates=(up,), faults=("bus lost",))])
    assert buf.updates == [live.UpdatePoint(0.02, "right", 1500.0)]
    assert buf.bin_tables == {"right": bins} and buf.replayed == {"right": ("1,2,3",)}
    assert buf.faults == ["bus lost"]


def test_legacy_dict_telemetry_maps_by_column_name() -> None:
    row = (1.0, 10.0, 20.0, 11.0, 21.0, 3.0, -3.0)
    msg = {"samples": [row], "loop": {"ticks": 100, "missed_deadlines": 2},
           "update": {"side": 1, "latency_ms": 900.0, "t_s": 1.0,
                      "bin_table": [{"key": [1, 0, 2], "latent": [1, 2, 3], "rmse_pct": 4.0}],
                      "replayed": ["1,0,2"], "current_latent": [1, 2, 3]}}  # fmt: skip
    b = live.legacy_batch(msg)
    s = b.samples[0]
    assert (s["phase_left_pct"], s["phase_right_pct"]) == (10.0, 20.0)
    assert (s["truth_left_pct"], s["truth_right_pct"]) == (11.0, 21.0)
    assert (s["torque_left_nm"], s["torque_right_nm"]) == (3.0, -3.0)
    assert math.isnan(s["applied_left_nm"])
    assert b.loop.ticks == 100 and b.loop.missed_deadlines == 2
    (u,) = b.updates
    assert u.side == "right" and u.bin_table[0].key == (1, 0, 2)


def test_torque_series_per_leg_with_reference_and_rmse() -> None:
    s = _samples(np.arange(100) / 100.0)
    out = live.torque_series(s, "LG", 1.0, _reference, decimate=4)
    assert out is not None and set(out) == {"left", "right"}
    left, right = out["left"], out["right"]
    assert len(left.t_s) == 25 and np.all(left.commanded_nm == 2.0)
    assert left.reference_nm is not None and np.all(left.reference_nm == 1.5)
    assert left.rmse_nm == pytest.approx(0.5) and right.rmse_nm == pytest.approx(2.5)
    for series in out.values():  # never NaN: uPlot would stop drawing
        assert np.all(np.isfinite(series.commanded_nm))


def test_without_truth_there_is_no_reference_and_no_nan() -> None:
    s = _samples(np.arange(50) / 100.0, truth=False)
    out = live.torque_series(s, "LG", 1.0, _reference)
    assert out is not None and out["left"].reference_nm is None
    assert math.isnan(out["left"].rmse_nm)
    ph = live.phase_series(s)
    assert ph is not None and ph.truth_pct is None
    assert all(np.all(np.isfinite(v)) for v in ph.estimate_pct.values())


def test_phase_error_is_on_the_circle() -> None:
    s = _samples(np.arange(200) / 100.0)
    ph = live.phase_series(s, decimate=1)
    assert ph is not None
    # truth is 1 % ahead on the left, 1 % behind on the right: 1 % RMSE each, across wraps.
    assert ph.rmse_pct["left"] == pytest.approx(1.0, abs=1e-6)
    assert ph.rmse_pct["right"] == pytest.approx(1.0, abs=1e-6)
    assert live.phase_error_pct(np.array([99.0]), np.array([1.0]))[0] == pytest.approx(-2.0)


def test_too_few_rows_give_no_chart() -> None:
    s = _samples(np.array([0.0]))
    assert live.torque_series(s, "LG", 1.0, _reference) is None
    assert live.phase_series(s) is None


def test_latency_series_keeps_each_legs_measurements() -> None:
    ups = [live.UpdatePoint(1.0, "left", 1000.0), live.UpdatePoint(2.0, "right", 2000.0),
           live.UpdatePoint(3.0, "left", 1400.0)]  # fmt: skip
    assert live.latency_series(ups[:1]) is None  # one leg only: stated in text instead
    lat = live.latency_series(ups)
    assert lat is not None
    assert list(lat.t_s) == [1.0, 2.0, 3.0]
    assert list(lat.latency_ms["left"]) == [1000.0, 1200.0, 1400.0]  # through its points
    assert list(lat.latency_ms["right"]) == [2000.0, 2000.0, 2000.0]
    assert lat.count == {"left": 2, "right": 1} and lat.max_ms == 2000.0
    assert list(lat.points["left"][1]) == [1000.0, 1400.0]


def test_bin_quantiles_compare_legs_with_different_bin_counts() -> None:
    def table(values: list[float]) -> tuple[BinInfo, ...]:
        return tuple(BinInfo(key=(i, 0, 0), latent=(0, 0, 0), rmse_pct=v)
                     for i, v in enumerate(values))  # fmt: skip

    assert live.bin_quantiles({"left": table([3.0])}, 2.5, 20.0) is None
    q = live.bin_quantiles(
        {"left": table([3.0, 30.0, 1.0, math.nan]), "right": table([5.0])}, 2.5, 20.0
    )
    assert q is not None
    assert q.counts == {"left": 3, "right": 1} and q.in_band == {"left": 1, "right": 1}
    assert q.rmse_pct["left"][0] == 30.0 and q.rmse_pct["left"][-1] == 1.0  # worst first
    assert np.all(np.diff(q.rmse_pct["left"]) <= 0)
    assert np.all(q.rmse_pct["right"] == 5.0)


def test_rmse_colour_bands() -> None:
    assert live.rmse_colour(1.0, 2.5, 20.0) == live.GREEN
    assert live.rmse_colour(2.5, 2.5, 20.0) == live.YELLOW
    assert live.rmse_colour(20.0, 2.5, 20.0) == live.RED
    assert live.rmse_colour(25.0, 2.5, 20.0) == live.PURPLE
    assert live.rmse_colour(math.nan, 2.5, 20.0) == live.GREY


def test_scene_points_anchor_each_leg_at_its_first_bin() -> None:
    bins = (BinInfo(key=(1, 2, 3), latent=(8.0, 16.0, 0.35), rmse_pct=5.0),
            BinInfo(key=(2, 2, 3), latent=(16.0, 16.0, 0.35), rmse_pct=1.0))  # fmt: skip
    origin: dict[str, Any] = {}
    pts = scene_points({"left": bins}, {"left": (8.0, 16.0, 0.35)}, {"left": ("2,2,3",)},
                       origin, 8.0, 0.1, 2.5, 20.0)  # fmt: skip
    left = pts["left"]
    assert left.bins.shape == (2, 3)
    assert left.bins[0] == pytest.approx([SIDE_OFFSET_X["left"], 0.0, 0.5], abs=1e-9)
    assert left.bins[1][0] == pytest.approx(SIDE_OFFSET_X["left"] + 1.0)
    assert left.replayed.shape == (1, 3) and left.replayed[0][0] == left.bins[1][0]
    assert tuple(left.colours[1]) == live.GREEN
    assert pts["right"].bins.shape == (0, 3) and pts["right"].current is None


# --- actions: one readable sentence for each refusal --------------------------------------
def test_domain_errors_read_as_their_message() -> None:
    exc = crud.InvalidInput("enter the subject's code first", field="code")
    assert readable(exc, "starting the session") == "Enter the subject's code first."
    text = readable(RuntimeUnavailable("the runtime could not start: can0 missing"), "x")
    assert text.startswith("The runtime could not start: can0 missing.")


def test_unexpected_errors_never_show_their_text() -> None:
    text = readable(TypeError("__init__() takes 2 positional arguments"), "starting a trial")
    assert "__init__" not in text and "TypeError" not in text
    assert text.startswith("Something went wrong while starting a trial")


def _req(task: str = "LG", speed: float = 1.0, incline: float = 0.0) -> TrialSpec:
    return TrialSpec(task, speed, incline)  # type: ignore[arg-type]


def test_trial_limits_come_from_the_clinic_config() -> None:
    limits = ClinicConfig(lg_speed_mps=(0.5, 1.2))
    # Refused with a sentence naming the limit, never clamped to it.
    with pytest.raises(Refused, match=r"Speed 5 m/s is outside the clinic's limit for .*level "
                       r"ground \(0.5–1.2 m/s\); nothing was started"):  # fmt: skip
        check_trial(limits, _req(speed=5.0))
    with pytest.raises(Refused, match=r"Speed 1.3 m/s is outside .*level ground \(0.5–1.2"):
        check_trial(limits, _req(speed=1.3))
    with pytest.raises(Refused, match=r"Incline 0 deg is outside .*above 0, at most 10 deg"):
        check_trial(limits, _req("RA", 0.8, 0.0))
    with pytest.raises(Refused, match=r"Incline 12 deg is outside .*at most 10 deg"):
        check_trial(limits, _req("RA", 0.8, 12.0))
    with pytest.raises(TrialSpecError, match="Task must be one of LG, RA, RD"):
        _req("XX")
    with pytest.raises(Refused, match=r"Incline 4 deg is outside .*0 deg on level ground"):
        check_trial(limits, _req("LG", 1.0, 4.0))
    ok = check_trial(limits, _req("LG", 1.2, 0.0))
    assert (ok.speed_mps, ok.incline_deg) == (1.2, 0.0)  # the limit itself is allowed
    assert limits_text(limits, "LG") == (
        "Clinic limits for level ground: speed 0.5–1.2 m/s, incline 0 deg (level ground)."
    )


class _FailingClinic:
    def start_trial(self, *a: Any, **k: Any) -> int:
        raise crud.Conflict("trial 3 is running; stop it first", field="trial")

    def close_session(self, session_id: int) -> dict[str, Any]:
        raise KeyError("internal")


class _Supervisor:
    running_trial = None


def test_actions_refuse_in_sentences() -> None:
    actions = Actions(_FailingClinic(), _Supervisor(), ClinicConfig())  # type: ignore[arg-type]
    with pytest.raises(Refused, match="^Start a session first"):
        actions.start_trial(None, _req())
    with pytest.raises(Refused) as err:
        actions.start_trial(1, _req())
    assert err.value.sentence == "Trial 3 is running; stop it first."
    with pytest.raises(Refused, match="^No trial is running"):
        actions.stop_trial()
    with pytest.raises(Refused, match="^Something went wrong while closing the visit"):
        actions.close_visit(1)
