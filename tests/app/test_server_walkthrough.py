"""The clinic flow through HTTP against a real server process, with a restart between visits."""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import pytest

from controller.recording.recorder import read_recording
from tests.app.conftest import Server

pytestmark = pytest.mark.slow


def _wait_updates(c, trial_id: int, seconds: float) -> None:  # noqa: ANN001
    """Let the trial run, checking once a second that it does, until what the test asserts
    afterwards has happened: over 1000 ticks, six updates and a replay buffer with bins (a
    fixed 35 s used to be waited; about 15 s reach this). The trial's own summary and
    buffer are then asserted; the ceiling only bounds a trial that never gets there."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        status = c.get("/api/status").json()
        assert status["trial"]["id"] == trial_id
        assert status["processes"]["controller"]["alive"]
        loop = (status.get("latest") or {}).get("loop", {})
        update = status.get("latest_update") or {}
        if loop.get("ticks", 0) > 1100 and loop.get("updates", 0) >= 6 and update.get("bins"):
            return
        time.sleep(1.0)


def test_two_visits_with_a_server_restart_between(server: Server, tmp_path: Path) -> None:
    with server.client() as c:
        r = c.post("/api/subjects", json={"code": "HEMI-007"})
        assert r.status_code == 201, r.text
        subject = r.json()
        assert c.post("/api/subjects", json={"code": "HEMI-007"}).status_code == 409
        r = c.post(f"/api/subjects/{subject['id']}/sessions", json={"resume": True})
        assert r.status_code == 201 and r.json()["restored_bins"] == 0
        session = r.json()
        r = c.post(
            f"/api/sessions/{session['id']}/trials",
            json={"task": "LG", "speed_mps": 1.0, "incline_deg": 0, "adapt": True, "replay": True},
        )
        assert r.status_code == 201, r.text
        trial = r.json()
        assert trial["state"] == "running"
        assert (
            c.post(
                f"/api/sessions/{session['id']}/trials", json={"task": "LG", "speed_mps": 1.0}
            ).status_code
            == 409
        )
        status = c.get("/api/status").json()
        assert all(p["alive"] and p["pid"] for p in status["processes"].values())
        _wait_updates(c, trial["id"], 120.0)
        r = c.post(f"/api/trials/{trial['id']}/stop")
        assert r.status_code == 200, r.text
        done = r.json()
        assert done["state"] == "completed" and done["recording_id"] is not None
        summary = done["summary"]
        assert summary["adaptation"]["updates"] >= 6
        assert summary["max_abs_torque_nm"] <= summary["torque_limit_nm"]
        assert c.get(f"/api/trials/{trial['id']}").json()["state"] == "completed"
        r = c.get(f"/api/recordings/{done['recording_id']}/download")
        assert r.status_code == 200
        mcap = tmp_path / "download.mcap"
        mcap.write_bytes(r.content)
        msgs = read_recording(mcap)
        # Every tick of the loop is in the recording (how many ticks ran depends on the
        # host's load, not on the recording).
        ticks = summary["loop"]["ticks"]
        assert ticks > 1000 and len(msgs["/hip/angles"]) >= 0.99 * ticks
        assert msgs["/adaptation/update"]
        buffer_1 = c.get(f"/api/subjects/{subject['id']}/buffer").json()
        assert buffer_1["bins"] > 0 and buffer_1["bins"] == sum(buffer_1["per_side"].values())
        r = c.post(f"/api/sessions/{session['id']}/close")
        assert r.status_code == 200 and r.json()["closed_at"] is not None
        r = c.get(f"/api/sessions/{session['id']}/export")
        assert r.status_code == 200
        zf = zipfile.ZipFile(io.BytesIO(r.content))
        meta = json.loads(zf.read("session.json"))
        assert meta["subject_code"] == "HEMI-007" and len(meta["trials"]) == 1
        assert any(n.endswith(".mcap") for n in zf.namelist())
        assert zf.read(meta["trials"][0]["recording_file"]) == mcap.read_bytes()
        assert json.loads(zf.read(meta["foxglove_layout"]))["layout"]  # opens in Foxglove
        assert set(meta) == {
            "foxglove_layout",
            "subject_code",
            "session_id",
            "started_at",
            "closed_at",
            "restored_bins",
            "trials",
            "visit_number",
            "bringup",
            "report_pdf",
            "report_html",
        }
        assert zf.read(meta["report_pdf"]).startswith(b"%PDF-")

    server.stop()
    server.start()
    with server.client() as c:
        subjects = c.get("/api/subjects").json()
        assert [s["code"] for s in subjects] == ["HEMI-007"]
        trials = c.get(f"/api/subjects/{subject['id']}/trials").json()
        assert trials[0]["state"] == "completed" and trials[0]["recording_id"] is not None
        assert c.get(f"/api/recordings/{trials[0]['recording_id']}/download").status_code == 200
        # History after the restart: the first visit, closed, with its completed trial.
        (visit1,) = c.get(f"/api/subjects/{subject['id']}/history").json()
        assert visit1["closed_at"] is not None
        assert [(t["id"], t["state"]) for t in visit1["trials"]] == [(trials[0]["id"], "completed")]
        assert visit1["trials"][0]["torque_rmse_nm"] is not None
        # Clinical data stays owner-only: nothing in the data dir is readable by others.
        for path in server.data_dir.rglob("*"):
            if path.name != "server.log":  # the test's own log of the server process
                assert path.stat().st_mode & 0o077 == 0, path
        r = c.post(f"/api/subjects/{subject['id']}/sessions", json={"resume": True})
        assert r.status_code == 201
        assert r.json()["restored_bins"] == buffer_1["bins"]
        assert c.get(f"/api/subjects/{subject['id']}/buffer").json() == buffer_1
        # The next trial's adaptation starts from those bins.
        visit2 = r.json()
        trial2 = c.post(
            f"/api/sessions/{visit2['id']}/trials", json={"task": "LG", "speed_mps": 1.0}
        ).json()
        deadline = time.monotonic() + 30.0
        update = None
        while update is None and time.monotonic() < deadline:
            time.sleep(1.0)
            update = c.get("/api/status").json()["latest_update"]
        assert update is not None
        assert update["bins"] >= buffer_1["per_side"][update["side"]]
        # E-STOP answers at once; the trial ends aborted in the background.
        assert c.post("/api/estop").status_code == 200
        deadline = time.monotonic() + 30.0
        state = "running"
        while state == "running" and time.monotonic() < deadline:
            time.sleep(0.5)
            state = c.get(f"/api/trials/{trial2['id']}").json()["state"]
        assert state == "aborted"
