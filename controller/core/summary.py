"""A trial's summary, typed: every key the three processes fill in, declared once.

The loop writes its part (:meth:`controller.control.loop.ControlLoop.summary`), the controller
process adds the start's timing, the recording, the device's faults and the trial's spec
(``run_plan``), the runtime adds the device's report and the trial's end (``state``,
``estop``); the database stores it as JSON, the API returns it, the page, the review and
the export read it. A key that is not declared here is a type error in every one of them.
Sections whose content is a table of figures (``loop``'s histograms, ``phase_vs_truth``)
stay plain mappings: their readers show them, they do not decide on them.
"""

from __future__ import annotations

from typing import Any, TypedDict


class LoopSummary(TypedDict, total=False):
    ticks: int
    missed_deadlines: int
    missed_deadline_s: list[float]
    #: Each miss's cause as the loop saw it, beside ``missed_deadline_s``; the trial's
    #: cause -> count (judged against the canary by the runtime); the newest misses' parts.
    missed_cause: list[str]
    miss_causes: dict[str, int]
    miss_detail: list[dict[str, Any]]
    slack_collections: dict[str, Any]
    period_jitter_p99_ms: float
    period_jitter_max_ms: float
    compute_ms: dict[str, Any]
    period_hist: dict[str, Any]
    jitter_hist: dict[str, Any]
    estimate_holds: dict[str, int]
    stalls: dict[str, Any]
    scheduling: dict[str, Any]
    runaway_guard: dict[str, Any]
    canary: dict[str, Any]
    imported_during_trial: list[str]
    missed_explained: int | None
    missed_unexplained: int | None
    missed_unjudged: int | None
    spin_share: float


class AdaptationSummary(TypedDict, total=False):
    updates: int
    rejected: int
    dropped_jobs: int
    #: Updates dropped as older than ``max_update_age_s`` when they reached the loop.
    stale_dropped: int
    max_update_age_s: float
    latency_ms: dict[str, Any]
    #: Each stage of an update (controller.control.stats.UPDATE_STAGES): n, p50, p99, max (ms).
    stages_ms: dict[str, Any]


class RecordingSummary(TypedDict, total=False):
    path: str
    messages: int
    dropped: int
    bytes: int
    failure: str | None


class TrialSummary(TypedDict, total=False):
    """What a trial reports when it ends (every key optional: a trial that never started
    has only some of them)."""

    # the loop
    loop: LoopSummary
    adaptation: AdaptationSummary
    heel_strikes: dict[str, int]
    #: Assistance that follows the patient: time assisted / held / reduced per side, the
    #: walking-state changes with their times, speed changes (controller/control/loop.py).
    assist: dict[str, Any]
    phase_vs_truth: dict[str, Any]
    phase_vs_labels: dict[str, Any]
    label_phase_rmse_pct: float | None
    inputs: dict[str, dict[str, int]]
    max_abs_torque_nm: float
    torque_limit_nm: float
    #: The trial's own fault, its sentence, and its kind (a FaultKind value).
    fault: str | None
    fault_kind: str | None
    log: list[str]
    log_dropped: int
    never_enabled: bool
    # the controller process
    start: dict[str, Any]
    memory_mb: dict[str, float | None]
    recording: RecordingSummary
    unknown_frames_seen: int
    unknown_frames: dict[str, int]
    #: Why the posture was checked at this trial's start (None: continuity held).
    posture_checked: str | None
    device_faults: list[dict[str, Any]]
    #: The trial's spec as asked for, and the ids it was run under.
    trial: dict[str, Any]
    process: dict[str, Any]
    # the runtime
    device: dict[str, Any]
    fault_timing: dict[str, Any]
    estop: bool
    state: str
    interrupted: bool
    load_ms: dict[str, float]
    #: Why the controller could not run the trial (it never ticked).
    error: str
    # the clinic
    stored_late: dict[str, Any]
    recording_error: str
    recording_recovered: bool
