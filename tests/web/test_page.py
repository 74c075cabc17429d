"""The page's state logic against a fake runtime: E-STOP latch, device availability, fault
banners, refusals. A real viser server on a free port, no browser and no processes."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.clinic.visits import TrialRow, VisitRow
from app.db import crud
from app.settings import Settings
from controller.core.config import load_config
from controller.core.messages import TELEMETRY_DTYPE, LoopHealth, TelemetryBatch, TrialState
from tests.app.conftest import TOKEN, free_port
from web.dashboard.page import Dashboard, PageState, torque_axis


@dataclass
class FakeSupervisor:
    state: dict[str, Any] = field(
        default_factory=lambda: {
            "phase": "idle",
            "estop": {"latched": False},
            "device": {"kind": "sim", "available": True, "reason": None},
            "processes": {},
            "trial": None,
            "latest": None,
            "latest_update": None,
            "faults": [],
        }
    )
    telemetry: deque[Any] = field(default_factory=lambda: deque(maxlen=10))
    acknowledged: list[int] = field(default_factory=list)
    running_trial: int | None = None

    def status(self) -> dict[str, Any]:
        return dict(self.state)

    def acknowledge_fault(self, fault_id: int) -> None:
        self.acknowledged.append(fault_id)
        self.state["faults"] = [f for f in self.state["faults"] if f["id"] != fault_id]


class FakeClinic:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def subject_by_code(self, code: str, create: bool = False) -> dict[str, Any]:
        raise crud.InvalidInput("enter the subject's pseudonymous code first", field="code")

    def estop(self) -> int | None:
        self.calls.append("estop")
        return None

    def clear_estop(self) -> None:
        self.calls.append("clear_estop")

    def close_session(self, session_id: int) -> dict[str, Any]:
        raise TypeError("a bug with internal details")


def _visit_with_a_finished_trial() -> VisitRow:
    trial = TrialRow(id=4, session_id=1, task="LG", speed_mps=1.0, incline_deg=0.0,
                     state=TrialState.COMPLETED, started_at="", duration_s=30.0, updates=9,
                     phase_rmse_pct=None, torque_rmse_nm=None, recording_id=1,
                     fault=None)  # fmt: skip
    return VisitRow(id=1, started_at="", closed_at=None, restored_bins=0, trials=(trial,))


@pytest.fixture
def page(tmp_path: Path) -> Iterator[tuple[Dashboard, FakeSupervisor, FakeClinic]]:
    settings = Settings(
        data_dir=tmp_path,
        database_url="sqlite://",
        token=TOKEN,
        config=load_config(),
        dashboard_port=free_port(),
    )
    sup, clinic = FakeSupervisor(), FakeClinic()
    dash = Dashboard(
        settings,
        clinic,
        sup,
        lambda task, speed, phase: np.zeros(len(phase)),  # type: ignore[arg-type]
    )
    dash.start()
    dash._stop.set()  # drive _tick() by hand
    assert dash._thread is not None
    dash._thread.join(5)
    try:
        yield dash, sup, clinic
    finally:
        dash.stop()


def _wait_idle(dash: Dashboard) -> None:
    deadline = time.monotonic() + 10
    while dash.busy is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert dash.busy is None


def test_latched_estop_blocks_trials_until_cleared(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, sup, clinic = page
    dash.session = {"id": 1, "subject_id": 1, "restored_bins": 0, "started_at": None}
    dash._tick()
    dash._sync_controls()
    assert not dash.start_button.disabled and dash.clear_button.disabled
    dash._on_estop()
    assert clinic.calls == ["estop"] and "E-STOP" in dash.message
    sup.state["estop"] = {"latched": True}
    dash._tick()
    assert dash.start_button.disabled and not dash.clear_button.disabled
    assert "E-STOP latched" in dash.status_md.content
    dash._submit("clearing the E-STOP", dash._clear)
    _wait_idle(dash)
    assert clinic.calls == ["estop", "clear_estop"]
    sup.state["estop"] = {"latched": False}
    dash._tick()
    assert not dash.start_button.disabled and dash.clear_button.disabled


def test_unavailable_device_is_shown_and_blocks_trials(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, sup, _clinic = page
    dash.session = {"id": 1, "subject_id": 1, "restored_bins": 0, "started_at": None}
    dash._tick()
    assert dash.export_button.disabled  # greyed out: the visit has no finished trial
    dash.visits = [_visit_with_a_finished_trial()]
    sup.state["device"] = {"kind": "can", "available": False, "reason": "can0 is down"}
    dash._tick()
    assert "Device unavailable" in dash.status_md.content
    assert "can0 is down" in dash.status_md.content
    assert dash.start_button.disabled
    assert not dash.export_button.disabled  # records and exports stay usable


def test_faults_show_as_banners_until_acknowledged(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, sup, _clinic = page
    dash._tick()
    assert not dash.faults_md.visible and not dash.ack_button.visible
    sup.state["faults"] = [
        {"id": 3, "message": "motor error on the left hip", "at_s": 12.5},
        {"id": 4, "message": "bus lost", "at_s": 13.0},
    ]
    dash._tick()
    assert dash.faults_md.visible and dash.ack_button.visible
    # One at a time (the panel holding E-STOP must not grow with a burst of faults).
    assert "motor error on the left hip" in dash.faults_md.content
    assert "(1 more after it)" in dash.faults_md.content
    dash._submit("acknowledging the fault", dash._ack)
    _wait_idle(dash)
    dash._tick()
    assert sup.acknowledged == [3]
    assert "motor error" not in dash.faults_md.content and dash.faults_md.visible
    assert "bus lost" in dash.faults_md.content and "more after it" not in dash.faults_md.content
    dash._submit("acknowledging the fault", dash._ack)
    _wait_idle(dash)
    dash._tick()
    assert sup.acknowledged == [3, 4] and not dash.faults_md.visible


def test_refusals_and_failures_are_sentences(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, _sup, _clinic = page
    dash._submit("starting the session", dash._start_session)
    _wait_idle(dash)
    assert dash.message == "**Enter the subject's pseudonymous code first.**"
    dash.session = {"id": 1, "subject_id": 1, "restored_bins": 0, "started_at": None}
    dash._submit("closing the visit", dash._close_visit)
    _wait_idle(dash)
    assert dash.message.startswith("**Something went wrong while closing the visit")
    assert "internal details" not in dash.message and "TypeError" not in dash.message
    dash.session = None
    dash._submit("starting the trial", dash._start)
    _wait_idle(dash)
    assert dash.message == (
        "**Start a session first: enter the subject code and press Start session.**"
    )


def test_typed_text_echoed_in_a_refusal_is_shown_as_text_never_markup(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, _sup, clinic = page
    typed = "<img src=x onerror=alert(1)> [x](javascript:alert(1)) **bold**"

    def refuse(code: str, create: bool = False) -> dict[str, Any]:
        raise crud.InvalidInput(f"{code!r} is not a valid subject code", field="code")

    clinic.subject_by_code = refuse  # type: ignore[method-assign]
    dash.code_input.value = typed
    dash._submit("starting the session", dash._start_session)
    _wait_idle(dash)
    assert "&lt;img src=x onerror=alert(1)&gt;" in dash.message, dash.message
    assert "<img" not in dash.message and "<" not in dash.message.replace("&lt;", "")
    assert "\\[x\\](javascript" in dash.message and "\\*\\*bold\\*\\*" in dash.message
    assert "<img" not in dash.status_md.content


LOOP = LoopHealth(ticks=0, missed_deadlines=0, period_ms=10.0, compute_ms=1.0,
                  jitter_p99_ms=0.1, updates=0)  # fmt: skip


def _batch(trial_id: int, t0: float) -> TelemetryBatch:
    s = np.zeros(5, dtype=TELEMETRY_DTYPE)
    s["t_s"] = t0 + np.arange(5) / 100.0
    for name in ("phase_left_pct", "phase_right_pct", "truth_left_pct", "truth_right_pct"):
        s[name] = (s["t_s"] * 90.0) % 100.0
    s["torque_left_nm"] = s["torque_right_nm"] = 2.0 * trial_id
    s["applied_left_nm"] = s["applied_right_nm"] = 2.0 * trial_id
    return TelemetryBatch(trial_id=trial_id, samples=s, loop=LOOP)


def _running(sup: FakeSupervisor, trial_id: int) -> None:
    sup.state["trial"] = {"id": trial_id, "elapsed_s": 0.0, "task": "LG", "speed_mps": 1.0,
                          "incline_deg": 0.0, "adapt": True, "replay": True,
                          "assist": True}  # fmt: skip
    sup.running_trial = trial_id


def test_live_plots_belong_to_one_trial(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    """Trial 1 ran 37 s; trial 2 starts while the ring still holds trial 1's batches (whose
    times run past trial 2's): the plots show trial 2 only, from its first batch on."""
    dash, sup, _clinic = page
    _running(sup, 1)
    sup.telemetry = deque((_batch(1, 32.0 + 0.05 * k) for k in range(100)), maxlen=200)
    dash._tick()
    assert dash.live.trial_id == 1 and dash.live.samples["t_s"].max() > 36.0
    _running(sup, 2)
    dash._tick()  # trial 2 picked up, none of its data yet: nothing of trial 1 is shown
    assert dash.live.trial_id == 2 and len(dash.live.samples) == 0
    assert "trial 2 (assisted): running" in dash.live_title_md.content
    sup.telemetry.append(_batch(2, 0.0))  # the loop's first tick
    dash._tick()
    t = dash.live.samples["t_s"]
    assert len(t) == 5 and t.min() == 0.0 and t.max() < 0.1
    assert np.all(dash.live.samples["torque_left_nm"] == 4.0)  # trial 2's values only
    plotted = dash.torque_plots["left"].data
    assert float(np.max(plotted[0])) < 0.1 and np.all(np.asarray(plotted[1]) == 4.0)
    assert "t = 0.0–0.0 s" in dash.live_title_md.content
    # Between trials: the last trial's plots stay, titled with its number and state.
    sup.state["trial"], sup.running_trial = None, None
    dash._tick()
    assert dash.live.trial_id == 2 and len(dash.live.samples) == 5
    assert "Live plots: trial 2" in dash.live_title_md.content


def test_status_line_never_says_running_beside_a_latched_estop(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    dash, sup, _clinic = page
    dash.session = {"id": 1, "subject_id": 1, "restored_bins": 0, "started_at": None,
                    "number": 1}  # fmt: skip
    _running(sup, 3)
    dash._tick()
    assert dash.page_state() is PageState.RUNNING and not dash.stop_button.disabled
    dash._on_estop()  # the supervisor still reports the trial for a moment
    line = dash.status_line()
    assert line in dash.status_md.content and "E-STOP LATCHED" in dash.status_md.content
    assert dash.page_state() is PageState.LATCHED
    assert "running" not in line and "aborting (E-STOP)" in line, line
    assert dash.stop_button.disabled and dash.start_button.disabled
    assert dash.estop_button.label == "E-STOP LATCHED" and not dash.clear_button.disabled
    # No glyph that needs an emoji font anywhere in the status.
    assert not any(ord(ch) >= 0x2600 for ch in dash.status_md.content)


def test_stop_trial_follows_the_state_even_after_a_stale_write(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    """The worker's end of Start trial and the refresh thread both set the controls; one
    interleaving left Stop trial disabled on a running trial (the refresh thread read
    ``busy`` just before the worker cleared it, and wrote last). The next tick puts the
    controls right again, whatever was written before."""
    dash, sup, _clinic = page
    dash.session = {"id": 1, "subject_id": 1, "restored_bins": 0, "started_at": None,
                    "number": 1}  # fmt: skip
    dash.busy = "starting the trial"
    _running(sup, 5)
    dash._tick()  # the trial is picked up while the worker is still busy
    assert dash.page_state() is PageState.RUNNING and dash.stop_button.disabled
    dash.busy = None  # the worker ends ...
    dash.stop_button.disabled = True  # ... and a stale write lands after its own sync
    dash._tick()
    assert not dash.stop_button.disabled and dash.start_button.disabled


def test_torque_charts_tick_the_magnitude_they_draw(
    page: tuple[Dashboard, FakeSupervisor, FakeClinic],
) -> None:
    """A 7.1 N·m peak was drawn with a single "0" tick (uPlot's automatic ticks on a short
    plot): the charts range symmetrically over the smallest of ±2, ±5, ±10 … N·m that
    holds what they draw, ticked at its ends, halves and zero."""
    assert torque_axis(7.1) == (10.0, (-10.0, -5.0, 0.0, 5.0, 10.0))
    assert torque_axis(0.0)[0] == 2.0 and torque_axis(-4.9)[0] == 5.0
    assert torque_axis(float("nan"))[0] == 2.0 and torque_axis(99.0)[0] == 30.0
    dash, sup, _clinic = page
    _running(sup, 4)  # its batches carry 8 N·m
    sup.telemetry = deque([_batch(4, 0.0)], maxlen=10)
    dash._tick()
    plot = dash.torque_plots["left"]
    assert plot.scales["y"]["range"] == (-10.0, 10.0)
    assert plot.axes[1]["splits"] == (-10.0, -5.0, 0.0, 5.0, 10.0)
    assert plot.axes[1]["label"] == "torque (N·m)"  # the units stay
