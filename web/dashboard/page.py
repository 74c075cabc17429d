"""The clinician dashboard page: owns the viser handles and wires the other parts.

Data flow: the runtime sends telemetry batches (~20/s) that the supervisor keeps in
``supervisor.telemetry`` (a bounded deque). One refresh thread here reads it at ~12 Hz into
:class:`web.dashboard.live.LiveBuffers` (one per trial: only that trial's batches enter),
turns it into plot arrays with the pure functions of :mod:`web.dashboard.live`, and pushes
plots, the gait-manifold scene (:mod:`web.dashboard.scene`) and texts to every browser in
one ``server.atomic()`` block. Buttons call :mod:`web.dashboard.actions` (the clinic
service, the same code as the HTTP API); slow ones run on one worker thread, E-STOP runs in
its callback so it never queues. Every refusal shows one sentence on the page; faults show
as banners until acknowledged.

Layout: E-STOP, Clear E-STOP and the one status line sit in their own panel at the top of
the left column, outside every scrolling panel; the visit's controls scroll below it, the
plots (Live, History and progress, Review) are tabs on the right.

The page's state is one :class:`PageState`, derived from the supervisor's status and the
page's own busy flag; the status line, the trial line and every control's enabled state
are computed from it, so they never contradict each other.

All state is server-wide, so a reload or a second browser shows the same page; a file
download (Export visit, a trial's recording) goes to the browser that asked for it.
"""

from __future__ import annotations

import contextlib
import contextvars
import enum
import html
import io
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from app.clinic.visits import BringUp, Progress, Review, TrialRow, VisitRow
from app.settings import Settings
from controller.control.torque import TorqueProfiles
from controller.core.messages import SIDES, TelemetryBatch, TrialState
from controller.core.spec import TrialSpec, TrialSpecError, as_sentence
from controller.core.tasks import TASK_NAMES, TASK_TABLE, parse_task
from web.dashboard import gate, live
from web.dashboard.actions import (
    Actions,
    ClinicService,
    Refused,
    SupervisorView,
    limits_text,
)
from web.dashboard.scene import ManifoldScene, scene_points

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
#: How often the refresh thread pushes (Hz): >= 10 Hz asked, little more so the browser
#: (often software-rendered, on the same cores as the loop) keeps up.
REFRESH_HZ = 12.0
NO_TIME: Any = {"x": {"time": False, "auto": True}}
LEG_COLOUR = {"left": "#1e5aa0", "right": "#c03030"}
NO_TRIALS = "no finished trial yet"
INT_TICKS: Any = [1, 2, 5, 10, 20, 50, 100, 200, 500]
#: Y axes: room for "-10.0" and a unit label; ticks at least every 22 px, so even a
#: 120 px chart carries several magnitudes.
Y_AXIS: Any = {"size": 52, "space": 22, "labelSize": 20, "gap": 4}
X_AXIS: Any = {"space": 50, "labelSize": 20}
#: Top padding so the highest tick label is not clipped; no cursor legend values ("--"):
#: the latest values are written under each chart.
PAD: Any = (14, 18, 0, 4)
LEGEND: Any = {"live": False}
#: Review shows this much of a trial at once (s); a slider moves the window.
REVIEW_WINDOW_S = 10.0
#: An assisted trial on a visit not zeroed starts only when Start trial is pressed again
#: within this many seconds of the question.
CONFIRM_S = 30.0
#: The tab title (viser's page says "Viser"): set once by a same-origin srcdoc frame, the
#: only script a markdown element can carry.
TAB_TITLE = (
    '<iframe title="tab title" style="display:none" '
    "srcdoc=\"<script>parent.document.title='hipexo'</script>\"></iframe>"
)


_MARKUP = re.compile(r"([\\`*_\[\]])")


def as_text(text: str) -> str:
    """``text`` as markdown that shows it as typed, never as markup: HTML escaped (a
    subject code ``<img src=x onerror=...>`` echoed in a refusal became a real ``<img>``)
    and markdown's emphasis, code and link characters backslash-escaped."""
    return _MARKUP.sub(r"\\\1", html.escape(text, quote=False))


class TrialView(enum.Enum):
    """The shown trial as the page knows it (the value: how the page writes it); the
    page's own input to :class:`PageState`. A faulted trial's text adds its reason."""

    NONE = "no trial yet"
    STARTING = "starting…"
    NOT_STARTED = "not started"
    RUNNING = "running"
    STOPPING = "stopping…"
    ENDING = "ending…"
    COMPLETED = "completed"
    ABORTED = "aborted"
    ABORTED_ESTOP = "aborted (E-STOP)"
    FAULTED = "faulted"

    @property
    def live(self) -> bool:
        """The runtime still runs the trial (its telemetry is the live plots')."""
        return self in (TrialView.RUNNING, TrialView.STOPPING)

    @property
    def unfinished(self) -> bool:
        """Running, stopping, or ended and its final state not read yet."""
        return self.live or self is TrialView.ENDING

    def text(self, fault: str | None = None) -> str:
        return f"faulted: {fault}" if self is TrialView.FAULTED and fault else self.value


class PageState(enum.Enum):
    """The page's one state (the value: the status line's words); every control's
    enabled state and the E-STOP's look derive from it."""

    NO_VISIT = "no visit open"
    READY = "ready"
    STARTING = "trial starting"
    RUNNING = "trial running"
    STOPPING = "trial stopping"
    ENDING = "trial ending"
    LATCHED = "E-STOP latched"
    UNAVAILABLE = "device unavailable"

    @property
    def trial_active(self) -> bool:
        return self in (PageState.STARTING, PageState.RUNNING, PageState.STOPPING)

    @property
    def holds_setup(self) -> bool:
        """A trial is on (or its end not yet read): subject, visit and trial settings
        stay as they are."""
        return self.trial_active or self is PageState.ENDING

    @property
    def can_start(self) -> bool:
        return self is PageState.READY

    @property
    def can_stop(self) -> bool:
        return self is PageState.RUNNING

    @property
    def latched(self) -> bool:
        return self is PageState.LATCHED

    @property
    def estop_label(self) -> str:
        """A latched E-STOP looks latched: its label and colour say so until cleared."""
        return "E-STOP LATCHED" if self.latched else "E-STOP"

    @property
    def estop_colour(self) -> str:
        return "dark" if self.latched else "red"

    @property
    def clear_colour(self) -> str | None:
        return "orange" if self.latched else None


#: The page state of a trial the page itself is starting, running, stopping or ending.
_TRIAL_PAGE_STATE = {
    TrialView.STARTING: PageState.STARTING,
    TrialView.STOPPING: PageState.STOPPING,
    TrialView.RUNNING: PageState.RUNNING,
    TrialView.ENDING: PageState.ENDING,
}


def _set_if_changed(handle: Any, attr: str, value: Any) -> None:
    """Send a value only when it changed: every message costs the browser a re-render."""
    if getattr(handle, attr) != value:
        setattr(handle, attr, value)


def _trial_label(t: TrialRow) -> str:
    incline = f" {t.incline_deg:g}°" if t.incline_deg else ""
    return f"Trial {t.id} — {t.task} {t.speed_mps:g} m/s{incline}, {t.kind}, {t.state.value}"


def state_text(t: TrialRow) -> str:
    if t.state is TrialState.ABORTED:
        return "aborted"
    if t.state is TrialState.FAULTED:
        return "faulted"
    return t.state.value


def bringup_markdown(b: BringUp) -> str:
    """The visit's bring-up results, all of them (zero and every direction check)."""
    lines = []
    if b.zeroed:
        lines.append(
            f"**Zero:** left {b.zero_left_deg or 0.0:+.1f}°, right {b.zero_right_deg or 0.0:+.1f}°"
            f" (at {b.zeroed_at})"
        )
    else:
        lines.append("**Zero:** not done on this visit (trials use zero offsets 0°, 0°).")
    if not b.direction_checks:
        lines.append("**Direction checks:** none on this visit.")
    for c in b.direction_checks:
        agrees = bool(c.get("agrees"))
        motion = c.get("motion_deg")
        moved = f"{float(motion):+.1f}°" if isinstance(motion, int | float) else "?"
        verdict = "agrees" if agrees else "DISAGREES: fix [motors] direction before assisting"
        lines.append(
            f"**Direction check, {c.get('side', '?')}** ({c.get('at', '')}): moved {moved}, "
            f"{verdict}."
        )
    return "  \n".join(lines)


def fault_banner(faults: list[dict[str, Any]]) -> str:
    """The safety panel's fault banner: the fault that Acknowledge fault acknowledges and
    how many wait after it. One fault at a time, so a burst of faults (a loaded host's
    motor watchdog trips) cannot grow the panel until E-STOP scrolls out of it."""
    if not faults:
        return ""
    f = faults[0]
    when = time.strftime("%H:%M:%S", time.localtime(float(f.get("at_s", 0.0))))
    more = f" ({len(faults) - 1} more after it)" if len(faults) > 1 else ""
    return f"**Fault** at {when}: {f.get('message', '')}{more}"


#: Torque chart ranges (N·m): the smallest that holds what is drawn is used.
TORQUE_RANGES_NM = (2.0, 5.0, 10.0, 15.0, 20.0, 30.0)


def torque_axis(peak_nm: float) -> tuple[float, tuple[float, ...]]:
    """A torque chart's symmetric y range and its ticks: the smallest of
    :data:`TORQUE_RANGES_NM` that holds ``peak_nm``, ticked at its ends, halves and zero.

    uPlot's automatic ticks on a 60 px tall plot left a single "0" on a chart whose peak
    was 7.1 N·m; fixed ticks at magnitudes a clinician reads (±5, ±10 N·m) say the size."""
    peak = abs(peak_nm) if np.isfinite(peak_nm) else 0.0
    r = next((v for v in TORQUE_RANGES_NM if peak <= v), TORQUE_RANGES_NM[-1])
    return r, (-r, -r / 2, 0.0, r / 2, r)


def torque_peak(data: tuple[NDArray[np.float64], ...]) -> float:
    """The largest finite magnitude of a chart's series (the first, time, left out)."""
    values = [np.asarray(d)[np.isfinite(d)] for d in data[1:]]
    return max((float(np.abs(v).max()) for v in values if v.size), default=0.0)


def history_markdown(visits: list[VisitRow], simulated: bool) -> str:
    """The History panel's text: one table per visit, newest visit first."""
    if not visits:
        return "No visits yet."
    parts = []
    for v in reversed(visits):
        closed = f", closed {v.closed_at}" if v.closed_at else ", **open**"
        zero = "zeroed" if v.bringup.zeroed else "not zeroed"
        parts.append(
            f"**Visit {v.number}** — {v.started_at}{closed} · {len(v.trials)} trial(s) · "
            f"{v.restored_bins} bins restored · {zero}, "
            f"{len(v.bringup.direction_checks)} direction check(s)"
        )
        if v.trials:
            head = "| # | Kind | Task | m/s | Walk s | State | Upd. | Bins | Phase % | Torque N·m |"
            sep = "|---|---|---|---|---|---|---|---|---|---|"
            if simulated:
                head += " Sim. phase % | Sim. torque N·m |"
                sep += "---|---|"
            rows = [head, sep]
            for t in v.trials:
                incline = f" {t.incline_deg:g}°" if t.incline_deg else ""
                row = (
                    f"| {t.id} | {t.kind} | {t.task}{incline} | {t.speed_mps:g} | "
                    f"{live.fmt(t.duration_s)} | {state_text(t)} | "
                    f"{t.updates if t.updates is not None else '–'} | "
                    f"{t.bins if t.bins is not None else '–'} | "
                    f"{live.fmt(t.label_phase_rmse_pct)} | {live.fmt(t.torque_label_rmse_nm, 2)} |"
                )
                if simulated:
                    row += f" {live.fmt(t.phase_rmse_pct)} | {live.fmt(t.torque_rmse_nm, 2)} |"
                rows.append(row)
            parts.append("\n".join(rows))
    legend = (
        "*Walk s: walking time (the loop's ticks). Phase %: estimate against the heel-strike "
        "labels the adaptation uses (last 20 s). Torque N·m: commanded against the profile "
        "at the labelled phase. Transparent trials command no torque (–).*"
    )
    if simulated:
        legend += " *Sim. columns: against the simulator's truth (simulation only).*"
    return legend + "\n\n" + "\n\n".join(parts)


class Dashboard:
    """The viser dashboard of one clinic server. ``start()`` binds, ``stop()`` ends it."""

    def __init__(
        self,
        settings: Settings,
        clinic: ClinicService,
        supervisor: SupervisorView,
        reference: live.Reference,
    ) -> None:
        self.settings = settings
        self.supervisor = supervisor
        self.actions = Actions(clinic, supervisor, settings.config.clinic)
        self.limits = settings.config.clinic
        self.reference = reference
        #: Only the simulator knows the true phase: truth series and texts only then.
        self.simulated = settings.config.device == "sim"
        ad = settings.config.adaptation
        self.rmse_low, self.rmse_high = ad.rmse_low_pct, ad.rmse_high_pct
        self.grid_pc, self.grid_dur = ad.grid_pc, ad.grid_duration_s
        self.server: viser.ViserServer | None = None
        #: What the gate shows viser's internal port; browsers' addresses by client id.
        self.secret = gate.new_secret()
        self.clients = gate.ClientAddresses()
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dashboard-action")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()
        self._controls_lock = threading.Lock()
        #: Each torque chart's current y range (N·m), by the chart's id.
        self._torque_range: dict[int, float] = {}
        # Clinic state, shared by every browser.
        self.subject: dict[str, Any] | None = None
        self.session: dict[str, Any] | None = None
        self.busy: str | None = None
        self.message = "Enter a subject code and press Start session."
        self.trial_id: int | None = None  # the trial shown (running or last finished)
        self.trial_info: dict[str, Any] | None = None
        self.trial_state = TrialView.NONE
        self.trial_fault: str | None = None  # a faulted trial's reason
        self.elapsed_s = 0.0
        self._pending_final: int | None = None  # a trial that ended; its final state unread
        self._confirm_until = 0.0  # an assisted trial without zero: confirmed until then
        self._confirmed_visit: int | None = None  # the visit whose clinician said go anyway
        self.visits: list[VisitRow] = []
        self.progress: Progress | None = None
        self._review_choices: dict[str, int] = {}
        self._review: Review | None = None
        self.status: dict[str, Any] = {}
        self.live = live.LiveBuffers()
        self.origin: dict[str, FloatArray] = {}
        self.scene_dirty = True
        self._pushed_updates = -1
        self.refresh_times: deque[float] = deque(maxlen=100)

    # --- lifecycle ------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The dashboard's public address (the gate's port, web/dashboard/gate.py)."""
        return f"http://{self.settings.host}:{self.settings.dashboard_port}"

    @property
    def internal_port(self) -> int:
        """viser's own port on 127.0.0.1: only the gate's connections are admitted."""
        assert self.server is not None
        return self.server.get_port()

    def start(self) -> Dashboard:
        # viser on a port the system picks; the configured port is the gate's. viser prints
        # its own (internal) address: not one to give a clinician, so it is not shown.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host="127.0.0.1", port=0, label="hipexo", verbose=False)
        self.clients = gate.guard_viser(self.server, self.secret)
        gate.attribute_callbacks(self.server, self.clients)
        self._build()
        self._thread = threading.Thread(target=self._refresh_loop, name="dashboard", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._worker.shutdown(wait=False, cancel_futures=True)
        if self.server is not None:
            self.server.stop()
            self.server = None

    # --- building the page ----------------------------------------------------------------
    def _build(self) -> None:
        assert self.server is not None
        gui = self.server.gui
        # The share button opens a public tunnel: patient data stays in the clinic.
        gui.configure_theme(
            show_share_button=False,
            control_width="large",
            titlebar_content=None,
            brand_color=(30, 90, 160),
        )
        gui.set_panel_label("hipexo — visit")

        self._build_safety(gui)
        self._build_visit_folder(gui)
        self._build_bringup_folder(gui)
        self._build_trial_folder(gui)
        with gui.add_folder("Gait manifold"):
            self.manifold_md = gui.add_markdown(self._manifold_legend(None))
        with gui.add_folder("Loop health"):
            self.loop_md = gui.add_markdown("")

        self._build_plots()
        self.scene = ManifoldScene(self.server.scene, self.grid_pc, self.grid_dur)
        self.scene.build()
        self.server.initial_camera.position = (2.5, -40.0, 20.0)
        self.server.initial_camera.look_at = (2.5, 0.0, 5.0)
        self._render_text()
        self._sync_controls()

    def _build_safety(self, gui: viser.GuiApi) -> None:
        # Safety first, in a panel of its own above the visit's controls: whatever
        # scrolls, E-STOP, Clear E-STOP and the status line stay on screen.
        self.safety_panel = gui.add_panel()
        with self.safety_panel.add_tab("Safety", viser.Icon.ALERT_OCTAGON):
            self.estop_button = gui.add_button(
                "E-STOP",
                color="red",
                icon=viser.Icon.ALERT_OCTAGON_FILLED,
                hint="Zero torque at once; the running trial is marked aborted. Latches.",
            )
            self.estop_button.on_click(lambda _e: self._on_estop())
            self.clear_button = gui.add_button(
                "Clear E-STOP",
                icon=viser.Icon.LOCK_OPEN,
                disabled=True,
                hint="After the cause is dealt with: allow trials to start again.",
            )
            self.clear_button.on_click(lambda _e: self._submit("clearing the E-STOP", self._clear))
            self.status_md = gui.add_markdown("")
            self.faults_md = gui.add_markdown("", visible=False)
            self.ack_button = gui.add_button(
                "Acknowledge fault", color="yellow", icon=viser.Icon.CHECK, visible=False
            )
            self.ack_button.on_click(lambda _e: self._submit("acknowledging the fault", self._ack))
            gui.add_markdown(TAB_TITLE)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(360)
        # Docked in the left column, above the visit's controls (its own cell: it scrolls
        # with nothing). Not floating over the scene: viser's notifications (the "software
        # WebGL rendering" notice on a PC without GPU acceleration, a download's progress)
        # sit at the scene's top-left and covered a floating panel; viser places them
        # right of the left-docked region, so nothing it shows covers E-STOP here.
        self.safety_panel.dock_above(gui.main_panel)

    def _build_visit_folder(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Subject and visit"):
            self.code_input = gui.add_text(
                "Subject code", "", hint="Pseudonymous code (never a name), e.g. S014."
            )
            self.code_input.on_update(lambda _e: self._on_code_change())
            self.fresh_checkbox = gui.add_checkbox(
                "Fresh start",
                False,
                hint="Ignore the subject's saved replay buffer and weights for this visit.",
            )
            self.session_button = gui.add_button("Start session", icon=viser.Icon.USER_CHECK)
            self.session_button.on_click(
                lambda _e: self._submit("starting the session", self._start_session)
            )
            self.session_md = gui.add_markdown("")
            self.export_button = gui.add_button(
                "Export visit",
                icon=viser.Icon.DOWNLOAD,
                hint="Download the visit's recordings (MCAP), session.json and a Foxglove "
                "layout as one zip.",
            )
            self.export_button.on_click(
                lambda e: self._submit("exporting the visit", lambda: self._export(e.client))
            )
            self.close_button = gui.add_button(
                "Close visit", icon=viser.Icon.DOOR_EXIT, hint="End this visit."
            )
            self.close_button.on_click(
                lambda _e: self._submit("closing the visit", self._close_visit)
            )

    def _build_bringup_folder(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Bring-up", expand_by_default=True):
            self.zero_button = gui.add_button(
                "Zero (patient standing)",
                icon=viser.Icon.TARGET,
                hint="At donning, with the patient standing still: the hip readings become "
                "this visit's zero, used by all its trials.",
            )
            self.zero_button.on_click(lambda _e: self._submit("zeroing", self._zero))
            self.redonned_checkbox = gui.add_checkbox(
                "Cuff re-donned",
                initial_value=False,
                hint="The cuffs were put on again: Zero counts a new donning, and the next "
                "trial needs that Zero first.",
            )
            self.direction_buttons = []
            for side in ("left", "right"):
                button = gui.add_button(
                    f"Direction check, {side}",
                    icon=viser.Icon.ARROWS_HORIZONTAL,
                    hint="A small, slow torque pulse (1.5 N·m, 0.4 s) on this hip; reports "
                    "whether it moved the way the configuration says.",
                )
                button.on_click(self._direction_handler(side))
                self.direction_buttons.append(button)
            self.bringup_md = gui.add_markdown("No visit open.")

    def _build_trial_folder(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Trial"):
            self.task_dropdown = gui.add_dropdown(
                "Task",
                TASK_NAMES,
                initial_value=TASK_NAMES[0],
                hint=", ".join(f"{t.value} {i.title}" for t, i in TASK_TABLE.items()) + ".",
            )
            # No min/max on the inputs: the browser would clamp a typed value silently.
            # The clinic's limits are shown below them and enforced with a sentence.
            self.speed_number = gui.add_number(
                "Speed (m/s)", 1.0, step=0.05, hint="Treadmill speed, within the limits below."
            )
            self.incline_number = gui.add_number(
                "Incline (deg)",
                0.0,
                step=0.5,
                disabled=True,
                hint="0 on level ground; ramps need a positive incline (limits below).",
            )
            self.limits_md = gui.add_markdown(limits_text(self.limits, TASK_NAMES[0]))
            self.adapt_checkbox = gui.add_checkbox(
                "Adapt", True, hint="Personalize the phase estimator online during the trial."
            )
            self.replay_checkbox = gui.add_checkbox(
                "Replay", True, hint="Replay stored gait patterns so earlier tasks stay learned."
            )
            self.assist_checkbox = gui.add_checkbox(
                "Assist",
                True,
                hint="Off: a transparent trial — the estimate runs and records, torque stays 0.",
            )
            self.note_text = gui.add_text(
                "Note", "", hint="Your note on this trial: kept with it, exported, recorded."
            )
            self.task_dropdown.on_update(lambda _e: self._on_task_change())
            self.adapt_checkbox.on_update(lambda _e: self._sync_controls())
            self.start_button = gui.add_button(
                "Start trial", color="green", icon=viser.Icon.PLAYER_PLAY
            )
            self.start_button.on_click(lambda _e: self._submit("starting the trial", self._start))
            self.stop_button = gui.add_button("Stop trial", icon=viser.Icon.PLAYER_STOP)
            self.stop_button.on_click(
                lambda _e: self._submit("stopping the trial", self._stop_trial)
            )
            self.trial_md = gui.add_markdown("")

    def _chart(
        self,
        series: list[Any],
        title: str,
        y_label: str,
        height: int,
        scales: Any = NO_TIME,
        x_label: str = "trial time (s)",
        axes_y: Any = None,
        **extra: Any,
    ) -> Any:
        assert self.server is not None
        axes: Any = ({**X_AXIS, "label": x_label}, {**Y_AXIS, "label": y_label, **(axes_y or {})})
        return self.server.gui.add_uplot(
            tuple(np.zeros(2) for _ in series),
            tuple(series),
            title=title,
            scales=scales,
            axes=axes,
            legend=LEGEND,
            padding=PAD,
            height=height,
            **extra,
        )

    def _torque_chart(self, side: str, title: str) -> Any:
        second = (
            {"label": "reference at true phase (N·m)", "stroke": "#e07020", "dash": (6, 4)}
            if self.simulated
            else {"label": "measured by the motor (N·m)", "stroke": "#e07020", "dash": (6, 4)}
        )
        series = [
            {"label": "time (s)"},
            {"label": "commanded (N·m)", "stroke": "#1e5aa0", "width": 2},
            second,
        ]
        r, splits = torque_axis(0.0)
        plot = self._chart(
            series,
            title,
            "torque (N·m)",
            170,
            scales={**NO_TIME, "y": {"auto": False, "range": (-r, r)}},
            axes_y={"splits": splits},
        )
        self._torque_range[id(plot)] = r
        return plot

    def _set_torque_chart(self, plot: Any, data: tuple[NDArray[np.float64], ...]) -> None:
        """Set a torque chart's data and, when the range it needs changes, its axis."""
        r, splits = torque_axis(torque_peak(data))
        if self._torque_range.get(id(plot)) != r:
            self._torque_range[id(plot)] = r
            x_axis, y_axis = plot.axes
            plot.axes = (x_axis, {**y_axis, "splits": splits})
            plot.scales = {**NO_TIME, "y": {"auto": False, "range": (-r, r)}}
        plot.data = data

    def _phase_chart(self, title: str) -> Any:
        series: list[Any] = [{"label": "time (s)"}]
        for side in SIDES:
            c = LEG_COLOUR[side]
            series.append({"label": f"{side} estimate (%)", "stroke": c, "width": 2})
            if self.simulated:
                series.append({"label": f"{side} truth, sim. (%)", "stroke": c, "dash": (4, 4)})
        return self._chart(
            series,
            title,
            "phase (%)",
            150,
            scales={"x": {"time": False, "auto": True}, "y": {"auto": False, "range": (0, 100)}},
        )

    def _latency_chart(self, title: str) -> Any:
        series = [{"label": "time (s)"}] + [
            {
                "label": f"{side} (ms)",
                "stroke": LEG_COLOUR[side],
                "width": 2,
                "points": {"show": True, "size": 6},
            }
            for side in SIDES
        ]
        return self._chart(series, title, "ms", 130)

    def _build_plots(self) -> None:
        assert self.server is not None
        gui = self.server.gui
        panel = gui.add_panel()
        self._build_live_tab(gui, panel)
        self._build_history_tab(gui, panel)
        self._build_review_tab(gui, panel)
        panel.dock_right()
        panel.set_width(520)

    def _build_live_tab(self, gui: viser.GuiApi, panel: Any) -> None:
        with panel.add_tab("Live data", viser.Icon.CHART_LINE):
            self.live_title_md = gui.add_markdown("**No trial yet** — plots appear at Start trial.")
            with gui.add_folder("Torque tracking"):
                gui.add_markdown(
                    "Commanded torque (solid) against "
                    + (
                        "its reference: the assistance profile at the *true* gait phase "
                        "(simulation). "
                        if self.simulated
                        else "the torque the motor reports (measured). "
                    )
                    + "Flexion positive."
                )
                self.torque_plots = {
                    side: self._torque_chart(side, f"{side.capitalize()} hip torque (N·m)")
                    for side in SIDES
                }
                # Running values as text, not in the chart titles: a title change makes
                # the client rebuild the chart, which at 12 Hz it never finishes.
                self.torque_md = gui.add_markdown("")
            with gui.add_folder("Gait phase"):
                self.phase_plot = self._phase_chart("Gait phase (% of cycle)")
                self.phase_md = gui.add_markdown("")
            with gui.add_folder("Bin RMSE"):
                gui.add_markdown(
                    "Phase RMSE of every stored gait pattern (bin) per leg, worst first, "
                    "against the fraction of that leg's bins. Bins inside the "
                    f"{self.rmse_low:g}–{self.rmse_high:g} % band are replayed (the worst "
                    "few at each update); below it they are served well, above it they are "
                    "treated as outliers."
                )
                self.rmse_plot = self._chart(
                    [
                        {"label": "fraction of bins"},
                        {"label": f"{self.rmse_low:g} %", "stroke": "#999999", "width": 1},
                        {"label": f"{self.rmse_high:g} %", "stroke": "#999999", "width": 1},
                    ]
                    + [
                        {"label": f"{side} bins (%)", "stroke": LEG_COLOUR[side], "width": 2}
                        for side in SIDES
                    ],
                    "Bin phase RMSE (%), worst first",
                    "bin RMSE (%)",
                    150,
                    x_label="fraction of the leg's bins (0 = worst)",
                    bands=({"series": (2, 1), "fill": "rgba(235,200,0,0.18)"},),
                )
                self.rmse_md = gui.add_markdown("")
            with gui.add_folder("Update latency"):
                gui.add_markdown(
                    "Time from the heel strike that triggers an update until the new "
                    "weights reach the loop (ms). The paper reports 1500 ± 300 ms, never over "
                    "3000 ms."
                )
                self.latency_plot = self._latency_chart("Update latency per leg (ms)")
                self.latency_md = gui.add_markdown("")

    def _build_history_tab(self, gui: viser.GuiApi, panel: Any) -> None:
        with panel.add_tab("History", viser.Icon.LIST):
            self.history_md = gui.add_markdown("Start a session to see the subject's visits.")
            self.progress_md = gui.add_markdown("")
            self.progress_plots = {}
            for key, label, unit, colour in (
                ("phase", "phase RMSE vs heel-strike labels", "phase (%)", "#1e5aa0"),
                ("torque", "torque RMSE vs profile at labels", "torque (N·m)", "#e07020"),
                ("bins", "bins in the replay buffer", "bins", "#2a9050"),
                ("updates", "adaptation updates", "updates", "#7040a0"),
            ):
                series: list[Any] = [
                    {"label": "trial"},
                    {
                        "label": label,
                        "stroke": colour,
                        "width": 2,
                        "points": {"show": True, "size": 8},
                    },
                ]
                if self.simulated and key in ("phase", "torque"):
                    series.append(
                        {
                            "label": "against truth (simulation only)",
                            "stroke": "#888888",
                            "dash": (4, 4),
                            "points": {"show": True, "size": 6},
                        }
                    )
                self.progress_plots[key] = self._chart(
                    series,
                    f"Progress: {label}",
                    unit,
                    130,
                    scales={"x": {"time": False, "auto": False, "range": (0.5, 1.5)}},
                    x_label="completed assisted trial (1 = first, across visits)",
                    visible=False,
                )
            self.review_dropdown = gui.add_dropdown(
                "Finished trial", (NO_TRIALS,), initial_value=NO_TRIALS
            )
            self.review_button = gui.add_button("Review trial", icon=viser.Icon.CHART_LINE)
            self.review_button.on_click(
                lambda _e: self._submit("reading the trial's recording", self._review_trial)
            )
            self.download_button = gui.add_button("Download recording", icon=viser.Icon.FILE)
            self.download_button.on_click(
                lambda e: self._submit(
                    "downloading the recording", lambda: self._download(e.client)
                )
            )

    def _build_review_tab(self, gui: viser.GuiApi, panel: Any) -> None:
        with panel.add_tab("Review", viser.Icon.HISTORY):
            self.review_md = gui.add_markdown(
                "Choose a finished trial in **History** and press **Review trial**."
            )
            self.review_slider = gui.add_slider(
                "Window start (s)", min=0.0, max=1.0, step=0.5, initial_value=0.0, disabled=True
            )
            self.review_slider.on_update(lambda _e: self._redraw_review())
            self.review_whole = gui.add_checkbox(
                "Whole trial", False, hint=f"Off: {REVIEW_WINDOW_S:g} s at a time."
            )
            self.review_whole.on_update(lambda _e: self._redraw_review())
            self.review_torque = {
                side: self._torque_chart(side, f"{side.capitalize()} hip torque (N·m), recorded")
                for side in SIDES
            }
            self.review_phase = self._phase_chart("Gait phase (% of cycle), recorded")
            self.review_latency = self._latency_chart("Update latency per leg (ms), recorded")

    def _manifold_legend(self, extra: str | None) -> str:
        lo, hi = self.rmse_low, self.rmse_high
        text = (
            "3-d scene (drag to rotate): each stored gait pattern (bin) is a point at "
            "PC1, PC2 (gait shape) and cycle duration, in grid cells.  \n"
            f"Colour = the bin's current phase RMSE: **green** < {lo:g} % (served well), "
            f"**yellow → red** {lo:g}–{hi:g} % (replay band; redder is worse), "
            f"**purple** > {hi:g} % (outlier, not replayed), grey = not yet scored.  \n"
            "**Blue sphere** = the current cycle; **black dot** in a bin = replayed at the "
            "last update."
        )
        return text + (f"\n\n{extra}" if extra else "")

    # --- actions --------------------------------------------------------------------------
    def _submit(self, doing: str, action: Callable[[], None]) -> None:
        """Run a slow action on the worker thread, one at a time; show its refusal."""
        with self._lock:
            if self.busy is not None:
                self.message = f"Please wait: the page is still {self.busy}."
                self._render_text()
                return
            self.busy = doing
        self.message = f"… {doing[:1].upper()}{doing[1:]}"
        self._render_text()
        self._sync_controls()

        def run() -> None:
            try:
                action()
            except Refused as exc:
                self.message = f"**{as_text(exc.sentence)}**"
            except Exception:  # never an exception's text on the page
                log.exception("dashboard action failed")
                self.message = f"**Something went wrong while {doing}; see the server log.**"
            finally:
                with self._lock:
                    self.busy = None
                self._render_text()
                self._sync_controls()

        # In the clicking browser's context: the audit log names it (gate.attribute_callbacks).
        self._worker.submit(contextvars.copy_context().run, run)

    def _on_code_change(self) -> None:
        """Typing another code clears everything shown of the previous subject."""
        code = str(self.code_input.value).strip()
        if self.subject is None or code == self.subject["code"]:
            return
        old = self.subject["code"]
        with self._lock:
            self.subject, self.session = None, None
            self.visits, self.progress = [], None
        self.trial_id, self.trial_info, self.trial_state = None, None, TrialView.NONE
        self._reset_live(None, keep_bins=False)
        self._clear_review()
        self._render_history()
        self.message = (
            f"Subject changed from {old} to {code or '(empty)'}: nothing of {old} is shown. "
            "Press Start session to open this subject's visit."
        )
        self._render_text()
        self._sync_controls()

    def _start_session(self) -> None:
        fresh = bool(self.fresh_checkbox.value)
        code = str(self.code_input.value)
        if self.subject is not None and self.subject["code"] != code.strip():
            self._on_code_change()
        subject, sess = self.actions.start_session(code, fresh)
        new_subject = bool(subject.get("created"))
        with self._lock:
            self.subject, self.session = subject, sess
        n = sess.get("number", sess["id"])
        if sess.get("resumed_open"):
            since = sess["started_at"]
            when = since.strftime("%Y-%m-%d %H:%M") if hasattr(since, "strftime") else ""
            self.message = (
                f"Visit {n} of {subject['code']} was still open (since {when}): continuing "
                "it"
                + (" (Fresh start applies only to a new visit)" if fresh else "")
                + ". To begin a new visit instead, press Close visit, then Start session."
            )
        elif new_subject:
            self.message = (
                f"New subject {as_text(subject['code'])}: visit 1 started (no saved data)."
            )
        else:
            how = "fresh start" if fresh else "resumed"
            self.message = (
                f"Visit {n} started for {subject['code']} ({how}); "
                f"{sess['restored_bins']} bins restored."
            )
        self.trial_id, self.trial_info, self.trial_state = None, None, TrialView.NONE
        self._reset_live(None, keep_bins=False)
        self._load_visit_bins()
        self._refresh_history()

    def _load_visit_bins(self) -> None:
        """Restored bins on the manifold as soon as the visit starts."""
        sess = self.session
        if sess is None:
            return
        try:
            tables = self.actions.visit_bins(int(sess["id"]))
        except Refused as exc:
            log.warning("dashboard: %s", exc.sentence)
            return
        except AttributeError:  # a clinic without the call (tests' fakes)
            return
        self.live.bin_tables = dict(tables)
        self.scene_dirty = True

    def _visit_row(self) -> VisitRow | None:
        sess = self.session
        if sess is None:
            return None
        return next((v for v in self.visits if v.id == sess["id"]), None)

    def _start(self) -> None:
        try:
            req = TrialSpec(
                task=parse_task(str(self.task_dropdown.value)),
                speed_mps=float(self.speed_number.value),
                incline_deg=float(self.incline_number.value),
                adapt=bool(self.adapt_checkbox.value),
                replay=bool(self.replay_checkbox.value),
                assist=bool(self.assist_checkbox.value),
                note=str(self.note_text.value),
            )
        except TrialSpecError as exc:
            raise Refused(exc.sentence) from None
        except ValueError as exc:  # a task the dropdown does not offer
            raise Refused(as_sentence(str(exc))) from None
        visit = self._visit_row()
        zeroed = bool(visit and visit.bringup.zeroed) or bool((self.session or {}).get("zeroed"))
        sess_id = (self.session or {}).get("id")
        unconfirmed = time.monotonic() > self._confirm_until and sess_id != self._confirmed_visit
        if req.assist and self.session is not None and not zeroed and unconfirmed:
            self._confirm_until = time.monotonic() + CONFIRM_S
            raise Refused(
                "This visit has not been zeroed, so the assisted trial would use zero "
                "offsets 0°, 0°: press Zero (patient standing) first, or press Start "
                f"trial again within {CONFIRM_S:.0f} s to start it without a zero."
            )
        if req.assist and not zeroed and sess_id is not None:
            self._confirmed_visit = sess_id  # asked once per visit
        self._confirm_until = 0.0
        self.trial_state = TrialView.STARTING
        self._render_text()
        try:
            trial_id = self.actions.start_trial(
                self.session["id"] if self.session else None,
                req,
                redonned=bool(self.redonned_checkbox.value),
            )
            redonned: Any = self.redonned_checkbox  # (viser types ``value`` read-only)
            redonned.value = False
            note: Any = self.note_text  # a note is one trial's
            note.value = ""
        except Refused:
            self.trial_state = TrialView.NOT_STARTED
            raise
        kind = "assisted" if req.assist else "transparent"
        self.message = f"Trial {trial_id} ({kind}) running: {req.task} at {req.speed_mps:g} m/s."
        # Stay busy until the refresh thread has picked the trial up, so Start trial
        # cannot be clicked twice in between.
        self._wait_for(lambda: self.trial_id == trial_id and self.trial_state is TrialView.RUNNING)

    def _stop_trial(self) -> None:
        self.trial_state = TrialView.STOPPING
        self._render_text()
        trial_id = self.actions.stop_trial()
        self.message = f"Trial {trial_id} stopped."
        self._wait_for(lambda: not self.trial_state.unfinished)

    def _wait_for(self, done: Callable[[], bool], timeout_s: float = 3.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            time.sleep(0.02)

    def _on_estop(self) -> None:
        # Directly in the callback, never queued behind the worker: zero torque now.
        try:
            trial_id = self.actions.estop()
        except Refused as exc:
            self.message = f"E-STOP: {as_text(exc.sentence)}"
        else:
            # The latch is known now, before the supervisor's next status: the page's state
            # is E-STOP latched from this moment, never "running" beside it.
            self.status = {**self.status, "estop": {"latched": True}}
            self.message = (
                f"E-STOP: torque zeroed, trial {trial_id} aborted."
                if trial_id is not None
                else "E-STOP: torque is zero (no trial was running)."
            )
        self._render_text()
        self._sync_controls()

    def _clear(self) -> None:
        self.actions.clear_estop()
        self.message = "E-STOP cleared: trials can start again."

    def _ack(self) -> None:
        faults = self.status.get("faults") or []
        if not faults:
            raise Refused("There is no fault to acknowledge.")
        self.actions.acknowledge_fault(int(faults[0]["id"]))
        self.message = "Fault acknowledged."

    def _zero(self) -> None:
        sess = self.session
        z = self.actions.zero(
            sess["id"] if sess else None, redonned=bool(self.redonned_checkbox.value)
        )
        self.message = (
            f"Zeroed: standing readings left {z['left_deg']:+.1f}°, right {z['right_deg']:+.1f}°"
            " — this visit's trials use them."
        )
        if sess is not None:
            sess["zeroed"] = True
        self._refresh_history()

    def _direction_handler(self, side: str) -> Callable[[Any], None]:
        def handler(_event: Any) -> None:
            self._submit("checking the direction", lambda: self._direction(side))

        return handler

    def _direction(self, side: str) -> None:
        sess = self.session
        r = self.actions.direction_check(sess["id"] if sess else None, side)
        verdict = "agrees with" if r.get("agrees") else "DISAGREES with"
        self.message = (
            f"Direction check, {side}: the hip moved {r.get('motion_deg', 0.0):+.1f}°, which "
            f"{verdict} the configured direction."
            + ("" if r.get("agrees") else " Fix [motors] direction before assisting.")
        )
        self._refresh_history()

    def _close_visit(self) -> None:
        sess = self.session
        self.actions.close_visit(sess["id"] if sess else None)
        assert sess is not None
        with self._lock:
            self.session = None
        self.message = (
            f"Visit {sess.get('number', sess['id'])} closed. Start a session to begin the "
            "subject's next visit."
        )
        self._refresh_history()

    def _export(self, client: Any) -> None:
        sess = self.session
        name, data = self.actions.export_visit(sess["id"] if sess else None)
        if client is None:
            raise Refused("The browser that asked for the export has gone; press it again.")
        client.send_file_download(name, data, save_immediately=True)
        self.message = f"Visit exported: {name} ({len(data) / 1e6:.1f} MB) is downloading."

    def _chosen_trial(self) -> int:
        choice = str(self.review_dropdown.value)
        if choice not in self._review_choices:
            raise Refused("Choose a finished trial in History first.")
        return self._review_choices[choice]

    def _download(self, client: Any) -> None:
        trial_id = self._chosen_trial()
        name, data = self.actions.recording(trial_id)
        if client is None:
            raise Refused("The browser that asked for the recording has gone; press it again.")
        client.send_file_download(name, data, save_immediately=True)
        self.message = f"Recording of trial {trial_id} is downloading ({name})."

    def _review_trial(self) -> None:
        review = self.actions.review(self._chosen_trial())
        self._review = review
        t = review.t_s[np.isfinite(review.t_s)]
        end = float(t[-1]) if t.size else 0.0
        slider: Any = self.review_slider
        slider.max = max(0.5, end - REVIEW_WINDOW_S)
        slider.value = 0.0
        slider.disabled = end <= REVIEW_WINDOW_S
        self._redraw_review()
        self.message = f"Review of trial {review.trial_id} is in the Review tab (right)."

    def _clear_review(self) -> None:
        self._review = None
        self.review_md.content = (
            "Choose a finished trial in **History** and press **Review trial**."
        )

    def _redraw_review(self) -> None:
        if self._review is None or self.server is None:
            return
        with self.server.atomic():
            self._draw_review(self._review)

    def _draw_review(self, r: Review) -> None:
        ok = np.isfinite(r.t_s)
        whole = bool(self.review_whole.value)
        t0 = float(self.review_slider.value)
        if not whole:
            ok &= (r.t_s >= t0) & (r.t_s <= t0 + REVIEW_WINDOW_S)
        for side in SIDES:
            cmd = r.torque_nm[side]
            ref = r.reference_nm[side] if self.simulated else cmd
            good = ok & np.isfinite(cmd)
            has_ref = bool(np.any(good & np.isfinite(ref)))
            if has_ref:
                good &= np.isfinite(ref)
            t = r.t_s[good]
            if len(t) < 2:
                continue
            self._set_torque_chart(
                self.review_torque[side], (t, cmd[good], ref[good] if has_ref else cmd[good])
            )
        est, truth = r.phase_pct, r.truth_pct
        good = ok & np.isfinite(est["left"]) & np.isfinite(est["right"])
        if self.simulated:
            both = np.isfinite(truth["left"]) & np.isfinite(truth["right"])
            if bool(np.any(good & both)):
                good &= both
        if int(good.sum()) >= 2:
            data: list[FloatArray] = [r.t_s[good]]
            for side in SIDES:
                data.append(est[side][good])
                if self.simulated:
                    tr = truth[side] if np.any(np.isfinite(truth[side][good])) else est[side]
                    data.append(tr[good])
            self.review_phase.data = tuple(data)
        lat = live.latency_series([live.UpdatePoint(*u) for u in r.updates])
        if lat is not None:
            self.review_latency.data = (lat.t_s, lat.latency_ms["left"], lat.latency_ms["right"])
        ups = np.asarray([u[2] for u in r.updates], dtype=np.float64)
        window = "whole trial" if whole else f"{t0:.1f}–{t0 + REVIEW_WINDOW_S:.1f} s shown"
        label = r.torque_label_rmse_nm
        text = (
            f"**Trial {r.trial_id}** ({r.kind}, {r.state.value}) — {r.task} at "
            f"{r.speed_mps:g} m/s, walking time {live.fmt(r.duration_s)} s; {window}.  \n"
        )
        if r.kind == "transparent":
            text += "**Torque:** none commanded (transparent trial)."
        else:
            text += (
                f"**Torque RMSE vs profile at the heel-strike labels:** left "
                f"{live.fmt(label.get('left'), 2)} N·m, right {live.fmt(label.get('right'), 2)} N·m"
            )
            if self.simulated:
                rmse = r.torque_rmse_nm
                text += (
                    f"  \n*Simulation only — vs profile at the true phase:* left "
                    f"{live.fmt(rmse.get('left'), 2)} N·m, right "
                    f"{live.fmt(rmse.get('right'), 2)} N·m"
                )
        text += f"  \n**Updates:** {len(ups)}" + (
            f", latency median {np.nanmedian(ups):.0f} ms, max {np.nanmax(ups):.0f} ms"
            if len(ups)
            else ""
        )
        self.review_md.content = text

    def _on_task_change(self) -> None:
        task = str(self.task_dropdown.value)
        incline: Any = self.incline_number
        if not TASK_TABLE[TASK_TABLE_KEYS[task]].ramp:
            incline.value = 0.0
        elif float(incline.value) <= 0.0:
            incline.value = min(5.0, self.limits.incline_limit_deg)
        self.limits_md.content = limits_text(self.limits, task)
        self._sync_controls()

    def _refresh_history(self) -> None:
        subject = self.subject
        if subject is None:
            return
        try:
            visits, progress = self.actions.history(int(subject["id"]))
        except Refused as exc:
            self.history_md.content = as_text(exc.sentence)
            return
        with self._lock:
            if self.subject is not subject:  # the subject changed meanwhile
                return
            self.visits, self.progress = visits, progress
        self._render_history()

    def _render_history(self) -> None:
        if self.subject is None:
            _set_if_changed(
                self.history_md, "content", "Start a session to see the subject's visits."
            )
            _set_if_changed(self.progress_md, "content", "")
            for plot in self.progress_plots.values():
                _set_if_changed(plot, "visible", False)
            _set_if_changed(self.bringup_md, "content", "No visit open.")
            self._review_choices = {}
            self._set_review_options((NO_TRIALS,))
            self._sync_controls()
            return
        _set_if_changed(self.history_md, "content", history_markdown(self.visits, self.simulated))
        visit = self._visit_row()
        _set_if_changed(
            self.bringup_md,
            "content",
            bringup_markdown(visit.bringup) if visit is not None else "No visit open.",
        )
        finished = [t for v in self.visits for t in v.trials if t.state.final]
        self._review_choices = {
            _trial_label(t): t.id for t in reversed(finished) if t.recording_id is not None
        }
        self._set_review_options(tuple(self._review_choices) or (NO_TRIALS,))
        self._render_progress()
        self._sync_controls()

    def _set_review_options(self, options: tuple[str, ...]) -> None:
        if tuple(self.review_dropdown.options) != options:
            dropdown: Any = self.review_dropdown
            dropdown.options = options
            dropdown.value = options[0]

    def _render_progress(self) -> None:
        p = self.progress
        if p is None:
            return
        n = len(p.trial_ids)
        x = np.arange(1, n + 1, dtype=np.float64)
        columns: dict[str, tuple[tuple[float, ...], tuple[float, ...] | None]] = {
            "phase": (p.label_phase_rmse_pct, p.phase_rmse_pct if self.simulated else None),
            "torque": (p.torque_label_rmse_nm, p.torque_rmse_nm if self.simulated else None),
            "bins": (p.bins, None),
            "updates": (p.updates, None),
        }
        for key, (values, truth) in columns.items():
            plot = self.progress_plots[key]
            y = np.asarray(values, dtype=np.float64)
            if n == 0 or not np.any(np.isfinite(y)):
                _set_if_changed(plot, "visible", False)
                continue
            # uPlot stops drawing at NaN: unknown values are left out by drawing the known
            # ones only; one trial is one point (the x range spans it, no edge-to-edge line).
            data: list[FloatArray] = [x, np.where(np.isfinite(y), y, np.nan)]
            if key in ("phase", "torque") and self.simulated:
                tr = np.asarray(truth if truth is not None else (), dtype=np.float64)
                data.append(tr if tr.size == n else np.full(n, np.nan))
            keep = np.isfinite(data[1])
            data = [d[keep] for d in data]
            for i in range(2, len(data)):
                data[i] = np.where(np.isfinite(data[i]), data[i], data[1])
            if len(data[0]) == 1:  # uPlot needs two x values: the point, and itself
                data = [np.repeat(d, 2) for d in data]
            plot.scales = {"x": {"time": False, "auto": False, "range": (0.5, max(1.5, n + 0.5))}}
            plot.data = tuple(data)
            _set_if_changed(plot, "visible", True)
        left_out = ", ".join(f"{tid} ({why})" for tid, why in p.left_out)
        text = (
            f"**Progress:** {n} completed assisted trial(s) plotted"
            + (f"; listed, not plotted: {left_out}" if left_out else "")
            + ". Phase: against the heel-strike labels, last 20 s; torque: commanded against "
            "the profile at the labelled phase."
            + (
                " Dashed grey: against the simulator's truth (simulation only)."
                if self.simulated
                else ""
            )
        )
        if n == 0:
            text = "**Progress:** no completed assisted trial yet" + (
                f" (listed, not plotted: {left_out})." if left_out else "."
            )
        _set_if_changed(self.progress_md, "content", text)

    # --- page state -----------------------------------------------------------------------
    def _latched(self) -> bool:
        return bool((self.status.get("estop") or {}).get("latched", False))

    def _device(self) -> dict[str, Any]:
        device = self.status.get("device")
        return device if isinstance(device, dict) else {}

    def _device_available(self) -> bool:
        return bool(self._device().get("available", True))

    def page_state(self) -> PageState:
        """The one state of the page, from the supervisor's status and the page's own."""
        if self._latched():
            return PageState.LATCHED
        of_trial = _TRIAL_PAGE_STATE.get(self.trial_state)
        if of_trial is not None:
            return of_trial
        if not self._device_available():
            return PageState.UNAVAILABLE
        if self.session is None:
            return PageState.NO_VISIT
        return PageState.READY

    def _trial_phrase(self, state: PageState, short: bool = False) -> str:
        """The shown trial and its state, as the status line and the trial panel say it;
        ``short``: without a fault's reason (the status line; the reason is in the fault
        banner and the trial panel), so the safety panel stays short enough for E-STOP
        never to scroll out of it."""
        if self.trial_id is None:
            return "none yet" if state is not PageState.STARTING else "starting"
        kind = "transparent" if not (self.trial_info or {}).get("assist", True) else "assisted"
        shown = self.trial_state.text(self.trial_fault)
        if state.latched and self.trial_state.unfinished:
            shown = "aborting (E-STOP)"
        if short:
            shown = shown.split(":", 1)[0]
        return f"{self.trial_id} ({kind}): {shown}"

    def _sync_controls(self) -> None:
        """Enable only what applies now, from the one page state.

        Called from the worker (an action ends) and from the refresh thread (every tick),
        so it holds its own lock and sends only what changed: two threads interleaving here
        once left Stop trial disabled on a running trial (the tick read ``busy`` just before
        the worker cleared it, and wrote last), and nothing re-synced it.
        """
        with self._controls_lock:
            self._sync_controls_locked()

    def _sync_controls_locked(self) -> None:
        state = self.page_state()
        busy = self.busy is not None
        active = state.holds_setup
        has_session = self.session is not None
        latched = state.latched
        visit = self._visit_row()
        finished = visit is not None and any(t.state.final for t in visit.trials)
        has_choice = bool(self._review_choices)
        ramp = TASK_TABLE[TASK_TABLE_KEYS[str(self.task_dropdown.value)]].ramp
        disabled: list[tuple[Any, bool]] = [
            (self.session_button, busy or active),
            (self.code_input, busy or active),
            (self.fresh_checkbox, busy or active),
            (self.start_button, busy or not state.can_start),
            (self.stop_button, busy or not state.can_stop),
            (self.clear_button, busy or not latched),
            # Close visit stays enabled during a trial: it answers with a sentence instead.
            (self.close_button, busy or not has_session),
            (self.export_button, busy or not finished),
            (self.review_button, busy or not has_choice),
            (self.download_button, busy or not has_choice),
            (self.incline_number, busy or active or not ramp),
            (self.replay_checkbox, busy or active or not self.adapt_checkbox.value),
        ]
        for b in (self.zero_button, *self.direction_buttons):
            disabled.append((b, busy or not has_session or active or latched))
        for h in (self.task_dropdown, self.speed_number, self.adapt_checkbox, self.assist_checkbox):
            disabled.append((h, busy or active))
        for handle, off in disabled:
            _set_if_changed(handle, "disabled", off)
        _set_if_changed(self.estop_button, "label", state.estop_label)
        _set_if_changed(self.estop_button, "color", state.estop_colour)
        _set_if_changed(self.clear_button, "color", state.clear_colour)

    def status_line(self) -> str:
        """One line: subject, visit, trial, state, device, from the one page state."""
        state = self.page_state()
        with self._lock:
            subject, sess = self.subject, self.session
        who = subject["code"] if subject else "none"
        if subject and subject.get("created") and sess and sess.get("number") == 1:
            who += " (new subject)"
        visit = f"{sess.get('number', sess['id'])} (open)" if sess else "none open"
        device = self._device()
        kind = device.get("kind", "?")
        dev = f"{kind}, available" if device.get("available", True) else f"{kind}, UNAVAILABLE"
        return (
            f"**Subject** {as_text(who)} · **Visit** {visit} · "
            f"**Trial** {self._trial_phrase(state, short=True)} · **State** {state.value} · "
            f"**Device** {dev}"
        )

    def _render_text(self) -> None:
        state = self.page_state()
        with self._lock:
            subject, sess = self.subject, self.session
        if subject is None:
            session_text = "**Subject:** none — **visit:** none"
        elif sess is None:
            session_text = f"**Subject:** {as_text(subject['code'])} — **visit:** none open"
        else:
            started = sess["started_at"]
            when = started.strftime("%Y-%m-%d %H:%M") if hasattr(started, "strftime") else ""
            new = " (new subject)" if subject.get("created") and sess.get("number") == 1 else ""
            session_text = (
                f"**Subject:** {as_text(subject['code'])}{new} — "
                f"**visit {sess.get('number', sess['id'])}**"
                f" (opened {when})  \n**Restored bins:** {sess['restored_bins']}"
            )
        _set_if_changed(self.session_md, "content", session_text)
        info = self.trial_info or {}
        if self.trial_id is None:
            trial_text = f"**Trial:** {self._trial_phrase(state)}"
        else:
            ctx = ""
            if info:
                ctx = f" — {info.get('task')}, {float(info.get('speed_mps', 0.0)):g} m/s"
                if info.get("incline_deg"):
                    ctx += f", {float(info['incline_deg']):g} deg"
                ctx += ", adapt" if info.get("adapt") else ", no adaptation"
                ctx += " + replay" if info.get("replay") else ""
            trial_text = (
                f"**Trial {self._trial_phrase(state)}**{ctx}  \n"
                f"**Walking time:** {self.elapsed_s:.1f} s"
            )
        _set_if_changed(self.trial_md, "content", trial_text)
        lines = [self.status_line()]
        device = self._device()
        if not device.get("available", True):
            lines.append(
                f"**Device unavailable** ({device.get('kind', '?')}): "
                f"{device.get('reason') or 'no reason given'}. Records and exports still "
                "work; trials cannot start."
            )
        if state.latched:
            lines.append(
                '<div style="background:#b00020;color:white;padding:4px 8px;'
                'border-radius:4px;font-weight:bold">E-STOP LATCHED — torque is zero. '
                "Clear E-STOP once the cause is dealt with.</div>"
            )
        lines.append(self.message)
        _set_if_changed(self.status_md, "content", "  \n".join(lines))
        faults = self.status.get("faults") or []
        text = fault_banner(faults)
        _set_if_changed(self.faults_md, "content", text)
        _set_if_changed(self.faults_md, "visible", bool(faults))
        _set_if_changed(self.ack_button, "visible", bool(faults))

    # --- live data ------------------------------------------------------------------------
    def _reset_live(self, trial_id: int | None, keep_bins: bool = True) -> None:
        """New buffers for ``trial_id``: nothing of the previous trial is plotted again;
        the bins (the visit's replay buffer) carry over unless the visit changed."""
        bins = dict(self.live.bin_tables) if keep_bins else {}
        self.live = live.LiveBuffers(trial_id=trial_id)
        self.live.bin_tables = bins
        self.origin = {}
        self.scene_dirty = True
        self._pushed_updates = -1
        if self.server is not None:
            self.scene.clear()
            with self.server.atomic():
                self._clear_plots()

    def _clear_plots(self) -> None:
        empty = np.zeros(2)
        for side in SIDES:
            self._set_torque_chart(self.torque_plots[side], (np.array([0.0, 0.1]), empty, empty))
        n = len(self.phase_plot.data)
        self.phase_plot.data = (np.array([0.0, 0.1]), *(empty for _ in range(n - 1)))
        self.latency_plot.data = (np.array([0.0, 0.1]), empty, empty)
        for md in (self.torque_md, self.phase_md, self.latency_md):
            md.content = ""

    def _refresh_loop(self) -> None:
        period = 1.0 / REFRESH_HZ
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self._tick()
            except Exception:  # a bad message must not kill the page
                log.exception("dashboard refresh failed")
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _tick(self) -> None:
        old = self.status
        self.status = self.supervisor.status()
        trial = self.status.get("trial")
        running_id = trial["id"] if trial else None
        changed = (
            old.get("estop") != self.status.get("estop")
            or old.get("device") != self.status.get("device")
            or old.get("faults") != self.status.get("faults")
        )
        if running_id is not None and (running_id != self.trial_id or not self.trial_state.live):
            if running_id != self.trial_id:
                self._reset_live(running_id)
            self.trial_id, self.trial_info = running_id, dict(trial or {})
            self.trial_state = TrialView.RUNNING
            self.elapsed_s = 0.0
            self._pending_final = None
            changed = True
        elif running_id is None and self.trial_state.live:
            self._pending_final = self.trial_id
            self.trial_state = TrialView.ENDING
            changed = True
        if self._pending_final is not None:
            changed |= self._read_final_state(self._pending_final)
        self.scene_dirty |= self.live.ingest(self._batches())
        if trial:
            # Walking time: the newest sample's tick time (the one definition History uses).
            self.elapsed_s = max(
                self.elapsed_s, self.live.last_t if self.live.samples.size else 0.0
            )
        # Every tick (only changes are sent): the controls converge on the page state
        # even if an action's end and a state change raced.
        self._sync_controls()
        if trial or changed or self.scene_dirty:
            self._push(trial is not None)

    def _batches(self) -> list[TelemetryBatch]:
        """New telemetry from the supervisor's ring (no locks: a deque snapshot)."""
        for _ in range(3):
            try:
                msgs = list(self.supervisor.telemetry)
                break
            except RuntimeError:  # mutated while copying; try again
                continue
        else:
            return []
        return [
            m if isinstance(m, TelemetryBatch) else live.legacy_batch(m, self.trial_id or 0)
            for m in msgs
        ]

    def _read_final_state(self, trial_id: int) -> bool:
        """The finished trial's state from History (the database, written just after)."""
        self._refresh_history()
        row = next((t for v in self.visits for t in v.trials if t.id == trial_id), None)
        if row is None or not row.state.final:
            return False  # not written yet; try on the next tick
        self._pending_final = None
        if row.state is TrialState.ABORTED:
            self.trial_state = TrialView.ABORTED_ESTOP if self._latched() else TrialView.ABORTED
        elif row.state is TrialState.FAULTED:
            self.trial_state, self.trial_fault = TrialView.FAULTED, row.fault
        else:
            self.trial_state = TrialView.COMPLETED
        if row.duration_s is not None:
            self.elapsed_s = row.duration_s
        return True

    def _push(self, live_trial: bool) -> None:
        assert self.server is not None
        with self.server.atomic():
            self._render_text()
            if live_trial or len(self.live.samples):
                self._push_time_plots()
            self._render_live_title()
            if self.scene_dirty:  # bins change only at adaptation updates
                self._push_bins()
                self.scene_dirty = False
        self.refresh_times.append(time.monotonic())

    def live_title(self) -> str:
        """What the live plots show: the trial's number and state, and its time range."""
        if self.trial_id is None:
            return "**No trial yet** — plots appear at Start trial."
        span = self.live.time_range()
        shown = f"t = {span[0]:.1f}–{span[1]:.1f} s" if span else "waiting for the first data"
        return f"**Live plots: trial {self._trial_phrase(self.page_state())}** · {shown}"

    def _render_live_title(self) -> None:
        _set_if_changed(self.live_title_md, "content", self.live_title())

    def refresh_hz(self) -> float:
        """Measured plot refresh rate over the last pushes (Hz)."""
        ts = list(self.refresh_times)
        if len(ts) < 2 or time.monotonic() - ts[-1] > 1.0:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    def _push_time_plots(self) -> None:
        info = self.trial_info or {"task": "LG", "speed_mps": 1.0}
        task, speed = str(info.get("task", "LG")), float(info.get("speed_mps", 1.0))
        samples = self.live.samples
        torque = live.torque_series(samples, task, speed, self.reference)
        if torque is not None:
            latest = []
            for side, s in torque.items():
                if self.simulated and s.reference_nm is not None:
                    second = s.reference_nm
                else:
                    ok = np.isfinite(samples[f"applied_{side}_nm"])
                    applied = samples[f"applied_{side}_nm"]
                    second = (
                        np.interp(s.t_s, samples["t_s"][ok], applied[ok])
                        if ok.sum() >= 2
                        else s.commanded_nm
                    )
                self._set_torque_chart(self.torque_plots[side], (s.t_s, s.commanded_nm, second))
                what = "reference" if self.simulated else "measured"
                latest.append(
                    f"{side} commanded {s.commanded_nm[-1]:+.1f}, {what} {second[-1]:+.1f}"
                )
            text = f"**Latest (N·m):** {'; '.join(latest)}"
            if self.simulated:
                text += (
                    f"  \n*Simulation only* — RMSE vs reference, last {live.WINDOW_S:.0f} s: "
                    f"left {live.fmt(torque['left'].rmse_nm, 2)}, right "
                    f"{live.fmt(torque['right'].rmse_nm, 2)} N·m"
                )
            if not (self.trial_info or {}).get("assist", True):
                text += "  \nTransparent trial: no torque is commanded."
            _set_if_changed(self.torque_md, "content", text)
        phase = live.phase_series(samples)
        if phase is not None:
            data: list[FloatArray] = [phase.t_s]
            for side in SIDES:
                data.append(phase.estimate_pct[side])
                if self.simulated:
                    tr = phase.truth_pct or phase.estimate_pct
                    data.append(tr[side])
            self.phase_plot.data = tuple(data)
            text = (
                f"**Latest estimate:** left {phase.estimate_pct['left'][-1]:.0f} %, right "
                f"{phase.estimate_pct['right'][-1]:.0f} %"
            )
            if self.simulated:
                text += (
                    f"  \n*Simulation only* — solid = estimate, dashed = truth; RMSE last "
                    f"{live.WINDOW_S:.0f} s: left {live.fmt(phase.rmse_pct['left'])} %, right "
                    f"{live.fmt(phase.rmse_pct['right'])} %"
                )
            _set_if_changed(self.phase_md, "content", text)
        ups = self.live.updates
        if len(ups) != self._pushed_updates:
            self._pushed_updates = len(ups)
            lat = live.latency_series(ups)
            if lat is not None:
                self.latency_plot.data = (lat.t_s, lat.latency_ms["left"], lat.latency_ms["right"])
                text = (
                    f"**Updates:** left {lat.count['left']}, right {lat.count['right']} · last "
                    f"{lat.last.latency_ms:.0f} ms ({lat.last.side}) · max {lat.max_ms:.0f} ms"
                )
            elif ups:
                text = f"**Updates:** {len(ups)} ({ups[-1].side} only so far)"
            else:
                text = "**Updates:** none yet (the first comes after a few heel strikes)"
            _set_if_changed(self.latency_md, "content", text)
        sched = (self.status.get("processes") or {}).get("controller", {}).get("scheduling")
        _set_if_changed(
            self.loop_md,
            "content",
            live.loop_text(self.live.loop, self.refresh_hz(), (sched or {}).get("line")),
        )

    def _push_bins(self) -> None:
        q = live.bin_quantiles(self.live.bin_tables, self.rmse_low, self.rmse_high)
        if q is not None:
            n = len(q.fraction)
            self.rmse_plot.data = (
                q.fraction,
                np.full(n, self.rmse_low),
                np.full(n, self.rmse_high),
                q.rmse_pct["left"],
                q.rmse_pct["right"],
            )
            text = (
                f"**Bins:** left {q.counts['left']} ({q.in_band['left']} in the replay band), "
                f"right {q.counts['right']} ({q.in_band['right']} in the band)"
            )
        else:
            text = "**Bins:** none yet on both legs (binning starts after 4 updates)"
        _set_if_changed(self.rmse_md, "content", text)
        self.origin = {}  # re-anchored at every draw: bins and the current cycle share it
        points = scene_points(
            self.live.bin_tables,
            self.live.current,
            self.live.replayed,
            self.origin,
            self.grid_pc,
            self.grid_dur,
            self.rmse_low,
            self.rmse_high,
        )
        self.scene.draw(points)
        n_rep = sum(len(v) for v in self.live.replayed.values())
        n_bins = {s: len(self.live.bin_tables.get(s, ())) for s in SIDES}
        _set_if_changed(
            self.manifold_md,
            "content",
            self._manifold_legend(
                f"Bins: left {n_bins['left']}, right {n_bins['right']}; replayed at the last "
                f"updates: {n_rep}."
            ),
        )


TASK_TABLE_KEYS = {t.value: t for t in TASK_TABLE}


def start_dashboard(
    settings: Settings, clinic: ClinicService, supervisor: SupervisorView, profiles: TorqueProfiles
) -> Dashboard:
    """Start the dashboard for a server; ``.stop()`` it when the server ends."""
    return Dashboard(settings, clinic, supervisor, profiles.torque_nm).start()


def profiles_for(settings: Settings) -> TorqueProfiles:
    """The torque profiles the controller uses, for the reference line of the plots."""
    cfg = settings.config
    return TorqueProfiles.load(
        cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
    )
