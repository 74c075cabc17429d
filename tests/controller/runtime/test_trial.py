"""A whole trial through real processes: sim device over socketcand, adaptation, MCAP."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from controller.recording.recorder import read_metadata, read_recording

TOPICS = (
    "/hip/angles",
    "/gait/events",
    "/phase/estimate",
    "/torque/command",
    "/adaptation/update",
    "/replay/bins",
    "/loop/stats",
    "/log",
    "/sim/truth",
)


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, str]:
    out = tmp_path_factory.mktemp("trial") / "t.mcap"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(
            [
                "trial",
                "--device",
                "sim",
                "--population",
                "hemiplegic",
                "--subject-seed",
                "1",
                "--task",
                "LG",
                "--speed",
                "1.0",
                "--duration",
                "15",
                "--out",
                str(out),
            ]
        )
    assert rc == 0
    summary = json.loads(out.with_name("t.summary.json").read_text())
    return out, summary, buf.getvalue()


def test_trial_prints_its_summary_last_and_writes_it_beside_the_recording(trial) -> None:
    out, summary, stdout = trial
    last = json.loads(stdout.strip().splitlines()[-1])
    assert last["loop"]["ticks"] == summary["loop"]["ticks"]
    for key in ("ticks", "missed_deadlines", "period_jitter_p99_ms"):
        assert key in summary["loop"]
    for key in ("updates", "latency_ms"):
        assert key in summary["adaptation"]
    assert summary["torque_limit_nm"] == 15.0
    # Ticks follow absolute deadlines: never more than duration x rate. A stalled host
    # skips some (this VM stalls for up to ~180 ms), so the lower bound is loose: the
    # test checks the loop ran the trial, not how quiet the machine was.
    assert 1200 <= summary["loop"]["ticks"] <= 1500
    assert summary["adaptation"]["updates"] >= 4
    assert summary["fault"] is None
    # A canary ran beside the loop: every missed deadline is judged against it.
    loop = summary["loop"]
    assert loop["canary"]["ticks"] > 1000 and loop["canary"]["lateness_ms"]["p50"] is not None
    judged = loop["missed_explained"] + loop["missed_unexplained"] + loop["missed_unjudged"]
    assert judged == loop["missed_deadlines"] == len(loop["missed_deadline_s"])
    # The controller ran on the exported arrays: no torch, no simulator in its process.
    assert summary["process"]["torch_loaded"] is False
    assert summary["start"]["first_tick_ms"] > 0


def test_recording_is_a_readable_mcap_with_every_channel(trial) -> None:
    out, summary, _ = trial
    msgs = read_recording(out)
    for topic in TOPICS:
        assert msgs.get(topic), f"no messages on {topic}"
    meta = read_metadata(out)
    assert meta["subject_code"] == "SIM-HEMI-1" and "software_version" in meta
    times = [t for t, _ in msgs["/hip/angles"]]
    assert np.all(np.diff(times) >= 0) and times[0] > 1.6e18  # Unix-epoch nanoseconds
    torques = np.array([[m["left_nm"], m["right_nm"]] for _, m in msgs["/torque/command"]])
    assert np.max(np.abs(torques)) <= summary["torque_limit_nm"]
    assert np.max(np.abs(torques)) > 1.0  # assistance was actually given
    sides = {m["side"] for _, m in msgs["/gait/events"]}
    assert sides == {"left", "right"}
    ups = [m for _, m in msgs["/adaptation/update"]]
    assert len(ups) == summary["adaptation"]["updates"]
    assert all(u["latency_ms"] > 0 for u in ups)


def test_estimate_tracks_the_simulated_truth_in_the_recording(trial) -> None:
    out, _, _ = trial
    msgs = read_recording(out)
    est = np.array(
        [
            [
                m["left_pct"] if m["left_pct"] is not None else np.nan,
                m["right_pct"] if m["right_pct"] is not None else np.nan,
            ]
            for _, m in msgs["/phase/estimate"]
        ]
    )
    truth = np.array([[m["left_phase_pct"], m["right_phase_pct"]] for _, m in msgs["/sim/truth"]])
    # Each tick records its estimate before its truth (the first ticks, before the
    # device's first truth frame, have none): pair each truth with its tick's estimate.
    t_est = np.array([t for t, _ in msgs["/phase/estimate"]])
    t_truth = np.array([t for t, _ in msgs["/sim/truth"]])
    idx = np.searchsorted(t_est, t_truth, side="right") - 1
    err = np.mod(est[idx] - truth + 50, 100) - 50
    rmse = np.sqrt(np.nanmean(err[200:] ** 2))
    assert rmse < 20.0  # ~12 % unadapted; a broken pipeline would be ~29 % (uniform)


def test_motors_end_at_zero_torque(trial) -> None:
    _, summary, _ = trial
    final = summary["device"]["summary"]["final_applied_torque_nm"]
    assert final == {"left": 0.0, "right": 0.0}
