"""One whole trial in real time, headless (``hipexo trial``), through the runtime.

:func:`run_trial` opens a :class:`~controller.runtime.runtime.Runtime` (warm controller and
adaptation processes, the configured device: the simulated exoskeleton by default, or a
CAN bus), runs one trial for its duration and writes ``FILE.summary.json`` beside
``FILE.mcap``. Ctrl-C fades the torque to zero and finishes the file. :func:`run_trials`
runs several on one warm runtime (``hipexo soak``, ``hipexo bench``).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from controller.core.config import Config
from controller.core.messages import TrialPlan, TrialStarted
from controller.core.spec import TrialSpec
from controller.core.summary import TrialSummary
from controller.runtime.controller_process import rss_mb
from controller.runtime.runtime import Runtime, TrialResult


@dataclass(frozen=True)
class HeadlessTrial:
    """A trial without the clinic: its :class:`~controller.core.spec.TrialSpec` and what a
    script chooses beside it (how long, which simulated patient, the ids it is filed
    under)."""

    spec: TrialSpec
    duration_s: float
    population: str = "hemiplegic"
    subject_seed: int = 0
    seed: int = 0
    subject_code: str = "SIM"
    session_id: str = "0"

    def plan(self, cfg: Config, out: Path, trial_id: int = 0) -> TrialPlan:
        return TrialPlan(
            trial_id=trial_id,
            spec=self.spec.with_source(cfg.heel_strikes.source),
            duration_s=self.duration_s,
            out=str(out),
            subject_code=self.subject_code,
            session_id=self.session_id,
            population=self.population,
            subject_seed=self.subject_seed,
            seed=self.seed,
            replay_method=cfg.adaptation.method,
        )


def summary_path(out: Path) -> Path:
    return out.with_name(out.name.removesuffix(".mcap") + ".summary.json")


def _finish(runtime: Runtime, result: TrialResult, out: Path) -> TrialSummary:
    summary = result.summary.copy()
    summary.setdefault("memory_mb", {})
    procs = runtime.processes()
    summary["memory_mb"]["adaptation"] = rss_mb(procs["adaptation"]["pid"])
    summary["memory_mb"]["runtime"] = rss_mb()
    summary["state"] = result.state.value
    summary.setdefault("fault", result.fault)
    summary_path(out).write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary


def run_one(
    runtime: Runtime, req: HeadlessTrial, out: Path, trial_id: int, stop: threading.Event
) -> TrialSummary:
    """One trial on an open runtime, to its end (duration, fault, or ``stop``)."""
    runtime.reserve()
    requested = time.monotonic()
    started = runtime.start(req.plan(runtime.cfg, out, trial_id), requested_at=requested)
    interrupted = False
    if isinstance(started, TrialStarted):
        try:
            while True:
                result = runtime.wait(0.1)
                if result is not None and result.trial_id == trial_id:
                    break
                if stop.is_set():
                    result = runtime.stop()
                    break
        except KeyboardInterrupt:  # Ctrl-C: fade to zero, finish the file
            interrupted = True
            result = runtime.stop()
    else:
        result = started
    summary = _finish(runtime, result, out)
    summary["interrupted"] = interrupted or bool(summary.get("interrupted"))
    return summary


def run_trials(
    cfg: Config, trials: Iterable[tuple[HeadlessTrial, Path]], stop: threading.Event | None = None
) -> Iterator[TrialSummary]:
    """Trials back to back on one warm runtime; yields each summary."""
    stop = stop or threading.Event()
    with Runtime(cfg) as runtime:
        for k, (req, out) in enumerate(trials):
            if stop.is_set():
                return
            out.parent.mkdir(parents=True, exist_ok=True)
            summary = run_one(runtime, req, out, k, stop)
            summary["load_ms"] = dict(runtime.load_ms)
            yield summary


def run_trial(
    cfg: Config, req: HeadlessTrial, out: Path, shutdown: threading.Event | None = None
) -> TrialSummary:
    """``hipexo trial``: one trial on a runtime of its own."""
    stop = shutdown or threading.Event()
    try:
        return next(iter(run_trials(cfg, [(req, Path(out))], stop)))
    except KeyboardInterrupt:
        stop.set()
        raise
