"""The controller watches its supervisor: SIGSTOP of the real server during an assisted
simulated trial (its Stop, E-STOP and page are then unreachable). The server beats its
controller every 50 ms; silent past ``[control] supervisor_timeout_s`` (0.5 s) the
controller fades the torque to zero and ends the trial ``faulted`` (``supervisor_lost``),
while the server is still stopped. A trial without the stop runs on untouched."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from controller.core.config import load_config
from controller.recording.recorder import read_recording
from tests.app.conftest import Server, running_server

pytestmark = pytest.mark.slow

#: How long the server is stopped: well past the timeout, so the controller must act alone.
STOPPED_S = 3.0
#: The controller's fade at a stop (loop._stop_safely): at most 0.3 s.
FADE_S = 0.3
#: Slack for a loaded test host (the watch looks every 50 ms; its thread may be late).
SLACK_S = 1.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("supervisor")
    with running_server(root / "data", f"sqlite:///{root / 'hipexo.db'}") as srv:
        yield srv


def _wait(predicate: Any, seconds: float, what: str) -> Any:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _start_trial(c: httpx.Client, code: str) -> dict[str, Any]:
    sid = c.post("/api/subjects", json={"code": code}).json()["id"]
    sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()
    # Assisting from the first strides (the assist gate's start-up hold is tested on its
    # own): a lost supervisor must meet torque to fade.
    body = {"task": "LG", "speed_mps": 1.0, "assist_gating": False}
    r = c.post(f"/api/sessions/{sess['id']}/trials", json=body)
    assert r.status_code == 201, r.text
    trial: dict[str, Any] = r.json()
    _wait(lambda: c.get("/api/status").json()["trial"] is not None, 30, "the trial to run")
    return trial


def _ended(c: httpx.Client, trial_id: int) -> dict[str, Any]:
    out: dict[str, Any] = _wait(
        lambda: (t := c.get(f"/api/trials/{trial_id}").json())["state"] != "running" and t,
        30,
        "the trial to end",
    )
    return out


def _commands(c: httpx.Client, trial: dict[str, Any], tmp: Path) -> tuple[Any, Any]:
    """Wall-clock log times (ns) and commanded torques (N·m) of the trial's recording."""
    path = tmp / f"trial-{trial['id']}.mcap"
    path.write_bytes(c.get(f"/api/recordings/{trial['recording_id']}/download").content)
    msgs = read_recording(path)["/torque/command"]
    t = np.array([ts for ts, _ in msgs], dtype=np.int64)
    cmd = np.array([[m["left_nm"], m["right_nm"]] for _, m in msgs], dtype=float)
    return t, cmd


def test_a_stopped_server_fades_the_torque_and_ends_the_trial_supervisor_lost(
    server: Server, tmp_path: Path
) -> None:
    timeout_s = load_config().control.supervisor_timeout_s
    assert server.proc is not None
    with server.client() as c:
        trial = _start_trial(c, "SUP-1")
        time.sleep(4.0)  # walking, assisted
        stopped_at = time.time_ns()
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(STOPPED_S)
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        t = _ended(c, trial["id"])
        assert t["state"] == "faulted", t
        assert t["fault"].startswith("supervisor_lost: the server stopped answering"), t["fault"]
        assert t["summary"]["fault_kind"] == "supervisor_lost"
        times, cmd = _commands(c, t, tmp_path)
        # The page's banner (the server's faults) says so once the server answers again.
        banners = [f["message"] for f in c.get("/api/status").json()["faults"]]
        assert any("the server stopped answering" in m for m in banners), banners
        # Then the server answers again, and the next trial runs.
        again = _start_trial(c, "SUP-2")
        assert c.post(f"/api/trials/{again['id']}/stop").status_code == 200
        assert _ended(c, again["id"])["state"] == "completed"
    before = times < stopped_at
    assert np.abs(cmd[before]).max() > 1.0  # assisted when the server stopped
    moving = np.flatnonzero(np.abs(cmd).max(axis=1) > 0.0)
    last_torque_s = (times[moving[-1]] - stopped_at) / 1e9
    assert last_torque_s <= timeout_s + FADE_S + SLACK_S, last_torque_s
    # The trial ended while the server was still stopped, its last command zero.
    assert (times[-1] - stopped_at) / 1e9 < STOPPED_S
    assert np.all(cmd[-1] == 0.0)


def test_a_trial_whose_server_answers_runs_on(server: Server) -> None:
    with server.client() as c:
        trial = _start_trial(c, "SUP-3")
        time.sleep(3.0)
        assert c.get(f"/api/trials/{trial['id']}").json()["state"] == "running"
        assert c.post(f"/api/trials/{trial['id']}/stop").status_code == 200
        t = _ended(c, trial["id"])
    assert t["state"] == "completed" and t["fault"] is None, t
