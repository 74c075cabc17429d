"""Faults injected into the real processes of a running trial (issue 8, first part)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.recording.recorder import read_recording
from tests.app.conftest import Server, running_server

pytestmark = pytest.mark.slow


@pytest.fixture
def sqlite_server(tmp_path: Path) -> Iterator[Server]:
    with running_server(tmp_path / "data", f"sqlite:///{tmp_path / 'hipexo.db'}") as srv:
        yield srv


def _wait(predicate, seconds: float, what: str):  # noqa: ANN001, ANN202
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting for {what}")


def test_killed_adaptation_restarts_and_a_killed_controller_faults_at_zero_torque(
    sqlite_server: Server, tmp_path: Path
) -> None:
    with sqlite_server.client() as c:
        sid = c.post("/api/subjects", json={"code": "FAULT-1"}).json()["id"]
        sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()
        trial = c.post(
            f"/api/sessions/{sess['id']}/trials", json={"task": "LG", "speed_mps": 1.0}
        ).json()
        status = _wait(
            lambda: c.get("/api/status").json()["latest_update"] and c.get("/api/status").json(),
            30,
            "a first update",
        )
        old_pid = status["processes"]["adaptation"]["pid"]
        os.kill(old_pid, signal.SIGKILL)
        st = _wait(
            lambda: (
                (s := c.get("/api/status").json())["processes"]["adaptation"]["restarts"] == 1
                and s["processes"]["adaptation"]["alive"]
                and s
            ),
            20,
            "adaptation restart",
        )
        assert st["processes"]["adaptation"]["pid"] != old_pid
        assert st["processes"]["controller"]["alive"]
        first = st["latest"]["loop"]["updates"]
        _wait(
            lambda: c.get("/api/status").json()["latest"]["loop"]["updates"] > first + 1,
            30,
            "updates to resume after the restart",
        )

        ctrl = c.get("/api/status").json()["processes"]["controller"]["pid"]
        os.kill(ctrl, signal.SIGKILL)
        t = _wait(
            lambda: (x := c.get(f"/api/trials/{trial['id']}").json())["state"] != "running" and x,
            30,
            "the trial to end",
        )
        assert t["state"] == "faulted"
        assert "controller" in t["fault"]
        timing = t["summary"]["fault_timing"]
        # The motors' CAN watchdog zeroed torque: just over 50 ms after the last command.
        assert timing["torque_zero_ms"] is not None and 50 < timing["torque_zero_ms"] < 250
        assert t["recording_id"] is not None
        r = c.get(f"/api/recordings/{t['recording_id']}/download")
        assert r.status_code == 200
        path = tmp_path / "faulted.mcap"
        path.write_bytes(r.content)
        assert len(read_recording(path)["/hip/angles"]) > 100
        # A fresh, warm controller replaces the dead one; the fault waits on the page.
        st = _wait(
            lambda: (s := c.get("/api/status").json())["processes"]["controller"]["alive"] and s,
            60,
            "a new controller process",
        )
        assert st["trial"] is None and st["processes"]["controller"]["pid"] != ctrl
        assert any("controller" in f["message"] for f in st["faults"])


def _alive(pid: int) -> bool:
    """Running (a zombie whose parent died counts as ended)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("State:"):
                return "Z" not in line.split()[1]
    except OSError:
        return False
    return False


def test_killed_server_leaves_no_running_processes_and_the_trial_is_recovered(
    sqlite_server: Server, tmp_path: Path
) -> None:
    with sqlite_server.client() as c:
        sid = c.post("/api/subjects", json={"code": "FAULT-2"}).json()["id"]
        sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()
        trial = c.post(
            f"/api/sessions/{sess['id']}/trials",
            json={"task": "RA", "speed_mps": 0.8, "incline_deg": 5},
        ).json()
        time.sleep(6.0)
        pids = [p["pid"] for p in c.get("/api/status").json()["processes"].values()]
    assert all(pids)
    assert sqlite_server.proc is not None
    sqlite_server.proc.kill()  # SIGKILL: no clean-up of any kind
    sqlite_server.proc.wait(5)
    sqlite_server.proc = None
    _wait(lambda: not any(_alive(p) for p in pids), 15, "the children to notice and end")
    sqlite_server.start()
    with sqlite_server.client() as c:
        t = c.get(f"/api/trials/{trial['id']}").json()
        assert t["state"] == "aborted" and "server stopped" in t["fault"]
        assert t["recording_id"] is not None
        r = c.get(f"/api/recordings/{t['recording_id']}/download")
        path = tmp_path / "recovered.mcap"
        path.write_bytes(r.content)
        assert len(read_recording(path)["/hip/angles"]) > 100
        assert c.get("/api/status").json()["trial"] is None
        # The data that was there is still there, and a new trial can run.
        assert [s["code"] for s in c.get("/api/subjects").json()] == ["FAULT-2"]


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc: the children it has spawned so far)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                parent[int(d.name)] = int(stat[stat.rindex(")") + 2 :].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier} - found
        found |= frontier
    return found


def test_sigterm_while_the_runtime_loads_ends_the_server_within_seconds(tmp_path: Path) -> None:
    """A stop ends within seconds in every phase: SIGTERM to ``hipexo serve`` while its
    runtime is still loading (the API answers, the controller and adaptation processes are
    being started) once hung in "Waiting for application shutdown" for over two minutes.
    Here it must exit within 10 s, leave none of its processes behind, and start again on
    the same data."""
    srv = Server(tmp_path / "data", f"sqlite:///{tmp_path / 'hipexo.db'}")
    srv.data_dir.mkdir()
    srv.start(timeout_s=240)
    try:
        assert srv.proc is not None
        with srv.client() as c:
            phase = c.get("/api/status").json()["phase"]
        # The API answers before the runtime has opened (its processes load behind it).
        assert phase == "starting", f"the runtime had already opened ({phase}): nothing tested"
        children = _descendants(srv.proc.pid)
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        rc = srv.proc.wait(60)
        took = time.monotonic() - t0
        srv.proc = None
        assert took <= 10.0, f"SIGTERM while loading took {took:.1f} s to end the server"
        # uvicorn ends a graceful shutdown by re-raising the signal it caught.
        assert rc in (0, -signal.SIGTERM), f"exit status {rc}"
        _wait(lambda: not any(_alive(p) for p in children), 15, "its processes to end")
        log = srv.log_path.read_text()
        assert "Application shutdown complete" in log and "Traceback" not in log, log[-3000:]
        srv.start(timeout_s=240)  # the same data dir and ports start again
        with srv.client() as c:
            _wait(lambda: c.get("/api/status").json()["phase"] == "idle", 240, "the runtime")
    finally:
        srv.stop()
