"""One adaptation schedule: the control loop and the offline evaluation send the same jobs."""

from __future__ import annotations

import queue
from pathlib import Path

import numpy as np
import pytest

from controller.adaptation.schedule import AdaptationSchedule, Due
from controller.control.gait_events import KinematicHeelStrikeDetector, load_heel_strike_offset
from controller.control.loop import ControlLoop, LoopSpec, Reading
from controller.control.torque import TorqueProfiles
from controller.core.config import REPO_ROOT, load_config
from controller.core.messages import AdaptationJob
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.estimator.tcn import TCN
from controller.recording.recorder import Recorder, read_recording, trial_metadata
from controller.research.evaluation import heel_strike_labels, scheduled_updates
from controller.sim import gait

MODELS = REPO_ROOT / "configs" / "models"
PERIOD_NS = 10_000_000  # 100 Hz


def test_every_third_heel_strike_carries_the_last_two_cycles() -> None:
    sched = AdaptationSchedule(3, 2)
    got = [sched.heel_strike(t) for t in range(0, 900, 100)]
    assert [d is not None for d in got] == [False, False, True] * 3
    assert got[2] == Due(200, (0, 100, 200), (0, 100, 200))
    assert got[8] == Due(800, (600, 700, 800), (600, 700, 800))
    assert sched.count == 9 and sched.last_cycle() == (700, 800)
    # Labels travel with their heel strikes; a held update leaves once they are known.
    sched = AdaptationSchedule(1, 1)
    assert sched.heel_strike(10, 8) is None
    due = sched.heel_strike(20, 18)
    assert due == Due(20, (10, 20), (8, 18))
    sched.hold(due, [7, 17], ready_tick=25)
    assert sched.due(24) is None
    assert sched.due(25) == Due(25, (10, 20), (7, 17))
    assert sched.due(26) is None  # it left once
    assert Due(0, (0, 5), (30, 40)).fits(rf=31) and not Due(0, (0, 5), (29, 40)).fits(rf=31)
    assert not Due(0, (0, 5), (50, 50)).fits(rf=1)
    with pytest.raises(ValueError):
        AdaptationSchedule(0, 2)


class _Exo:
    """Plays a simulated recording sample by sample (tick k reads sample k)."""

    def __init__(self, rec: gait.GaitRecording) -> None:
        self.rec, self.k = rec, 0

    def read(self) -> Reading:
        k = min(self.k, len(self.rec) - 1)
        self.k += 1
        return Reading(
            (float(self.rec.hip_deg[k, 0]), float(self.rec.hip_deg[k, 1])),
            (0.0, 0.0),
            (bool(self.rec.heel_strike[k, 0]), bool(self.rec.heel_strike[k, 1])),
            (float(self.rec.phase_pct[k, 0]), float(self.rec.phase_pct[k, 1])),
        )

    def send(self, torque_nm: tuple[float, float]) -> None:
        pass


class _TickRecorder(Recorder):
    """A real MCAP recorder whose clock is the loop's tick: a message's log time says
    which tick recorded it."""

    loop: ControlLoop | None = None

    def now_ns(self) -> int:
        return (0 if self.loop is None else self.loop.tick) * PERIOD_NS


def _recorded_trial(
    path: Path, rec: gait.GaitRecording, **spec: object
) -> tuple[list[AdaptationJob], dict[str, list[tuple[int, dict]]]]:
    """Run the loop over ``rec`` into an MCAP file; the jobs it sent and the file."""
    source = spec.pop("heel_strikes", "force-plate")
    cfg = load_config()
    profiles = TorqueProfiles.load(
        cfg.resolve(cfg.paths.torque_profiles_dir), cfg.control.torque_limit_nm
    )
    models = [TCN.load(MODELS / f"{s}.pt") for s in ("left", "right")]
    jobs: queue.Queue = queue.Queue()
    meta = trial_metadata(subject_code="T", session_id=0, trial_id=0, config="{}")
    with _TickRecorder(path, meta) as recorder:
        loop = ControlLoop(
            cfg,
            LoopSpec(
                TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.parse(str(source))),
                len(rec) / 100.0,
                task_label="LG",
                **spec,  # type: ignore[arg-type]
            ),
            _Exo(rec),
            models,
            profiles,
            adapt_jobs=jobs,
            recorder=recorder,
            detectors=[KinematicHeelStrikeDetector(100.0) for _ in range(2)],
            clock=lambda: 0.0,
        )
        recorder.loop = loop
        for _ in range(len(rec)):
            loop.step(0.0)
    return [jobs.get_nowait() for _ in range(jobs.qsize())], read_recording(path)


def _strike_ticks(topics: dict[str, list[tuple[int, dict]]], side: int) -> np.ndarray:
    name = ("left", "right")[side]
    return np.array(
        [ns // PERIOD_NS for ns, p in topics["/gait/events"] if p["side"] == name], dtype=np.int64
    )


def _as_due(job: AdaptationJob) -> tuple[int, int, tuple[int, ...]]:
    return job.side, job.tick, tuple(job.first_tick + h for h in job.heel_strikes)


def test_the_evaluation_schedules_the_jobs_the_loop_sent_from_its_recorded_heel_strikes(
    tmp_path: Path,
) -> None:
    """Force-plate heel strikes: the ticks the loop recorded, fed to the schedule as the
    evaluation feeds it, give exactly the loop's jobs (same ticks, same bounds)."""
    rec = gait.simulate(gait.make_subject("hemiplegic", 5), [gait.Segment("LG", 1.0, 30)], 5)
    sent, topics = _recorded_trial(tmp_path / "t.mcap", rec)
    assert len(sent) >= 10
    cfg, rf = load_config(), TCN.load(MODELS / "left.pt").rf
    expected = []
    for side in range(2):
        ticks = _strike_ticks(topics, side)
        np.testing.assert_array_equal(ticks, rec.heel_strike_indices(side))
        for due in scheduled_updates(cfg, rec, side, 0, ticks):
            if due.fits(rf):
                expected.append((side, due.tick, due.labels))
    assert sorted(map(_as_due, sent)) == sorted(expected)


def test_kinematic_jobs_leave_with_the_evaluations_heel_strikes(tmp_path: Path) -> None:
    """Kinematic heel strikes, labels refined backwards: the loop holds each job until its
    labels are known; the evaluation feeds the schedule each heel strike at that tick.
    Both trigger on the same heel strikes. Known difference, not the schedule's: the
    loop refines the three detections of one update alone, the evaluation each detection
    with its predecessors (the stride that scales the offset is a median over the last
    intervals), so a label can differ by a few ticks (30 ms here) and the job leave up to
    two ticks apart;
    and the loop skips an update whose refinement window reaches before its first tick."""
    rec = gait.simulate(gait.make_subject("able-bodied", 1003), [gait.Segment("LG", 1.0, 30)], 4)
    offset = load_heel_strike_offset(MODELS / "heel_strike_offset.json")
    sent, topics = _recorded_trial(
        tmp_path / "k.mcap", rec, heel_strikes="kinematic", label_offset_fraction=offset
    )
    assert len(sent) >= 10
    trig, lab, _ = heel_strike_labels([rec], "kinematic", (offset, offset), 0)
    assert trig is not None and lab is not None
    cfg, rf = load_config(), TCN.load(MODELS / "left.pt").rf
    skipped = sum("skipped an update" in p["message"] for _, p in topics["/log"])
    for side in range(2):
        loop = [_as_due(j)[1:] for j in sent if j.side == side]
        offline = [
            (d.tick, d.labels)
            for d in scheduled_updates(cfg, rec, side, 0, trig[0][side], lab[0][side])
            if d.fits(rf)
        ]
        first = next(k for k, d in enumerate(offline) if abs(d[0] - loop[0][0]) <= 2)
        assert first <= skipped and len(offline) - first == len(loop)
        for (tick, labels), (want_tick, want_labels) in zip(loop, offline[first:], strict=True):
            assert abs(tick - want_tick) <= 2
            assert np.max(np.abs(np.subtract(labels, want_labels))) <= 3
