"""A visit's record from a real server, and a server whose terminal stays clean.

One ``hipexo serve`` process on a fresh data dir runs an ordinary simulated trial; then
the visit's recording downloads under the clinic's name, the closed visit exports,
``hipexo report`` reads the visit beside the running server (read-only), and after a
normal stop (SIGTERM) the server's output holds neither the bus keeper's EPIPE nor the
multiprocessing resource tracker's "leaked semaphore objects".
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from pypdf import PdfReader

from tests.app.conftest import TOKEN, Server, wait_until

pytestmark = pytest.mark.slow


def _report(server: Server, session_id: int, out: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, HIPEXO_TOKEN=TOKEN, HIPEXO_DATABASE_URL=server.database_url)
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "report", "--session", str(session_id)]
        + ["--out", str(out), "--data-dir", str(server.data_dir)],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )


@pytest.mark.timeout(600)
def test_a_trial_a_report_beside_the_server_and_a_clean_stop(tmp_path: Path) -> None:
    server = Server(tmp_path / "data", f"sqlite:///{tmp_path / 'data' / 'hipexo.db'}")
    server.data_dir.mkdir()
    server.start(timeout_s=240)
    try:
        with server.client() as c:
            subject = c.post("/api/subjects", json={"code": "HEMI-007"}).json()
            sess = c.post(f"/api/subjects/{subject['id']}/sessions", json={}).json()
            r = c.post(f"/api/sessions/{sess['id']}/trials", json={"task": "LG", "speed_mps": 1})
            assert r.status_code == 201, r.text
            trial = r.json()
            wait_until(
                "the trial to walk 3 s",
                lambda: (c.get("/api/status").json()["trial"] or {}).get("elapsed_s", 0) >= 3.0,
                timeout_s=120,
            )
            done = c.post(f"/api/trials/{trial['id']}/stop").json()
            assert done["state"] == "completed", done
            wait_until(
                "the runtime to be idle", lambda: c.get("/api/status").json()["trial"] is None
            )
            time.sleep(1.0)  # the bus keeper asks at 50 Hz: a kept dead socket fails at once
            r = c.get(f"/api/recordings/{done['recording_id']}/download")
            assert r.status_code == 200
            name = f"HEMI-007_visit01_trial{trial['id']:02d}.mcap"
            assert f'filename="{name}"' in r.headers["content-disposition"]
            assert c.post(f"/api/sessions/{sess['id']}/close").status_code == 200
            r = c.get(f"/api/sessions/{sess['id']}/export")
            assert r.status_code == 200
            assert f"recordings/{name}" in zipfile.ZipFile(io.BytesIO(r.content)).namelist()
        # The report, from the command line, while the server holds the data dir.
        made = _report(server, sess["id"], tmp_path / "visit.pdf")
        assert made.returncode == 0, made.stderr
        pages = PdfReader(tmp_path / "visit.pdf").pages
        text = " ".join(" ".join(p.extract_text() for p in pages).split())
        assert "Visit report: HEMI-007, visit 1" in text
        trials = text.split("Trials", 1)[1].split("Progress", 1)[0]
        assert f"{trial['id']} assisted LG 1 m/s" in trials and "completed" in trials, trials
        missing = _report(server, 99, tmp_path / "none.pdf")
        assert missing.returncode == 2 and "session 99 does not exist" in missing.stderr
        assert not (tmp_path / "none.pdf").exists()
        proc = server.proc
        assert proc is not None
    finally:
        server.stop()
    log = server.log_path.read_text()
    assert proc.returncode in (0, -signal.SIGTERM), log[-3000:]
    for line in ("EPIPE", "Broken pipe", "leaked semaphore", "Traceback"):
        assert line not in log, log[-3000:]
