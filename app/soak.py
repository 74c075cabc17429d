"""``hipexo soak``: back-to-back simulated trials with adaptation, checked for loss and drift.

The trials run in real time on one warm :class:`~controller.runtime.runtime.Runtime` (the same
processes a clinic day uses: controller and adaptation started once, a simulated
exoskeleton per trial), cycling through LG, RA and RD. After every trial its recording
is read back and compared with what the controller says it recorded. Reported: missed
deadlines, each process's memory after every trial and its growth from the second trial
to the last (the first trial pays one-off allocations), and anything lost (dropped or
unreadable messages, missing files).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from controller.core.config import Config
from controller.core.spec import TrialSpec
from controller.core.tasks import Task
from controller.recording.recorder import count_messages
from controller.runtime.trial import HeadlessTrial, run_trials

TASKS = (("LG", 1.0, 0.0), ("RA", 0.8, 5.0), ("RD", 0.6, 5.0))
PROCESSES = ("controller", "adaptation", "server")


def _growth_pct(values: list[float | None]) -> float | None:
    """Growth from the second trial to the last (None with fewer than three trials)."""
    vals = [v for v in values[1:] if v]
    if len(vals) < 2:
        return None
    return round(100.0 * (vals[-1] - vals[0]) / vals[0], 2)


def soak(
    cfg: Config, minutes: float, out: Path, trial_s: float = 30.0, quiet: bool = False
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + minutes * 60.0

    def plan() -> Iterator[tuple[HeadlessTrial, Path]]:
        k = 0
        while time.monotonic() < deadline - 3.0:
            remaining = deadline - time.monotonic()
            duration = max(5.0, min(trial_s, remaining - 2.0))
            task, speed, incline = TASKS[k % len(TASKS)]
            req = HeadlessTrial(
                TrialSpec(Task(task), speed, incline),
                duration,
                subject_seed=k % 5,
                seed=k,
                subject_code=f"SOAK-{k % 5}",
            )
            yield req, out / f"soak-{k:04d}.mcap"
            k += 1

    trials: list[dict[str, Any]] = []
    for k, summary in enumerate(run_trials(cfg, plan(), threading.Event())):
        path = Path(summary["recording"]["path"])
        # Counted without keeping them: the soak's own read-back must not show up as
        # the runtime's memory growth.
        read_back = count_messages(path)
        rec = summary["recording"]
        mem = summary["memory_mb"]
        row = {
            "trial": k,
            "task": summary["trial"]["task"],
            "duration_s": round(summary["trial"]["duration_s"], 1),
            "ticks": summary["loop"]["ticks"],
            "missed_deadlines": summary["loop"]["missed_deadlines"],
            "jitter_p99_ms": summary["loop"]["period_jitter_p99_ms"],
            "updates": summary["adaptation"]["updates"],
            "first_tick_ms": summary["start"]["first_tick_ms"],
            "fault": summary["fault"],
            "recorded": rec["messages"],
            "read_back": read_back,
            "dropped": rec["dropped"],
            "rss_mb": {
                "controller": mem.get("controller"),
                "adaptation": mem.get("adaptation"),
                "server": mem.get("runtime"),
            },
        }
        trials.append(row)
        if not quiet:
            print(json.dumps(row), flush=True)
    per_proc = {p: [t["rss_mb"][p] for t in trials] for p in PROCESSES}
    result = {
        "minutes": minutes,
        "trials": len(trials),
        "ticks": sum(t["ticks"] for t in trials),
        "missed_deadlines": sum(t["missed_deadlines"] for t in trials),
        "faults": [t["fault"] for t in trials if t["fault"]],
        "updates": sum(t["updates"] for t in trials),
        "lost_messages": sum(t["recorded"] - t["read_back"] + t["dropped"] for t in trials),
        "memory_mb": {
            p: {"second": v[1] if len(v) > 1 else None, "last": v[-1] if v else None}
            for p, v in per_proc.items()
        },
        "memory_growth_pct": {p: _growth_pct(v) for p, v in per_proc.items()},
        "per_trial": trials,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
