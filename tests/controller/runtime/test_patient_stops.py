"""A patient who stops mid-trial on the simulated exoskeleton (real processes, socketcand,
MCAP read back): no heel strike and no torque while standing, assistance back after."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout

import numpy as np
import pytest

from app.cli import main
from controller.recording.recorder import read_recording

STOP_S, WALK_S = 12.0, 20.0


@pytest.fixture(scope="module")
def stopped(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    d = tmp_path_factory.mktemp("stops")
    events = d / "events.toml"
    events.write_text(
        f'[[events]]\nat_s = {STOP_S}\nkind = "stop"\n[[events]]\nat_s = {WALK_S}\nkind = "walk"\n'
    )
    out = d / "t.mcap"
    args = ["trial", "--device", "sim", "--subject-seed", "3", "--task", "LG", "--speed", "1.0"]
    args += ["--duration", "32", "--events", str(events), "--out", str(out)]
    with redirect_stdout(io.StringIO()):
        assert main(args) == 0
    summary = json.loads(out.with_name("t.summary.json").read_text())
    return read_recording(out), summary


def _t(msgs: list[tuple[int, dict]], t0: int) -> np.ndarray:
    return (np.array([t for t, _ in msgs]) - t0) / 1e9


def test_no_torque_and_no_heel_strike_while_the_patient_stands(stopped) -> None:
    rec, summary = stopped
    t0 = rec["/hip/angles"][0][0]
    strikes = _t(rec["/gait/events"], t0)
    before = strikes[strikes < STOP_S + 3.0]
    last = before.max()
    after = strikes[strikes > last]
    assert after.min() > WALK_S, f"a heel strike at {after.min():.2f} s while standing"
    tq = rec["/torque/command"]
    t = _t(tq, t0)
    both = np.array([[m["left_nm"], m["right_nm"]] for _, m in tq], dtype=float)
    standing = (t >= last + 0.5) & (t < after.min())
    assert standing.sum() > 400
    rms = np.sqrt(np.nanmean(both[standing] ** 2, axis=0))
    assert rms.max() <= 0.5, f"torque while standing: {rms} N·m RMS"
    walking_before = (t > 5.0) & (t < STOP_S)
    assert np.abs(both[walking_before]).max() > 2.0  # it did assist before the stop
    assert np.abs(both[t > WALK_S + 8.0]).max() > 2.0  # and assists again after
    held = summary["assist"]["held_s"]
    assert min(held.values()) > (WALK_S - STOP_S) - 2.0


def test_the_assist_state_is_recorded_in_words_every_tick(stopped) -> None:
    rec, summary = stopped
    states = rec["/assist/state"]
    assert len(states) == len(rec["/hip/angles"])
    t = _t(states, rec["/hip/angles"][0][0])
    words = [m["left_state"] for _, m in states]
    standing = [w for w, ti in zip(words, t, strict=True) if STOP_S + 2.0 < ti < WALK_S]
    assert set(standing) == {"held: patient standing"}
    assert words[-1] == "assisting"
    kinds = [e["state"] for e in summary["assist"]["events"]]
    assert "held: patient standing" in kinds and kinds[-1] == "walking"
