"""The lab's path end to end: ``hipexo sim-device`` on socketcand, ``device = "can"``.

The server drives the exoskeleton exactly as on a lab's bus (nothing of the simulator in
its controller process), with heel strikes from the hip encoders as the lab configured
them: bring-up check, a visit, zeroing at donning, an assisted trial that adapts, a
transparent trial started while the patient walks on, whose recorded torque is zero. A
bus that is lost mid-trial and comes back, and a power cycle that moves a motor by a
rotor turn. And a lab whose bus is missing: the check names it, the server starts anyway
and refuses a trial with 503 naming it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from controller.recording.recorder import read_metadata, read_recording
from tests.app.conftest import TOKEN, Server, free_port

pytestmark = pytest.mark.slow

LAB = """device = "can"

[can]
interface = "socketcand"
channel = "can0"
host = "127.0.0.1"
port = {port}

[motors]
# A user-space bridge (socketcand to a Python device) on a shared host answers in
# milliseconds, not the bus's fraction of one.
reply_timeout_s = 0.02

[heel_strikes]
source = "kinematic"
"""

NO_BUS = """device = "can"

[can]
interface = "socketcan"
channel = "can0"
"""


def _start_device(tmp_path: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    """``hipexo sim-device`` on ``port``, once it accepts connections."""
    log = (tmp_path / "sim-device.log").open("ab")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "sim-device",
            "--port",
            str(port),
            "--subject-seed",
            "4",
            *extra,
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 120  # a loaded 2-core host imports slowly
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        assert proc.poll() is None, (tmp_path / "sim-device.log").read_text()
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("sim-device did not listen")


@pytest.fixture
def sim_device(tmp_path: Path) -> Iterator[int]:
    """A device whose patient walks on between trials (a treadmill kept running)."""
    port = free_port()
    proc = _start_device(tmp_path, port, "--walk-between-trials")
    try:
        yield port
    finally:
        proc.terminate()
        proc.wait(20)


def _serve(tmp_path: Path, config_text: str) -> Server:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(config_text)
    data = tmp_path / "data"
    data.mkdir()
    srv = Server(data, f"sqlite:///{tmp_path / 'hipexo.db'}", extra_args=["--config", str(cfg)])
    srv.start()
    return srv


def _wait_idle(c, seconds: float = 120.0) -> dict:  # noqa: ANN001
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        st = c.get("/api/status").json()
        if st["phase"] in ("idle", "unavailable"):
            return st
        time.sleep(0.3)
    raise AssertionError("the runtime did not become ready")


def _assisting(c, updates: int, torque_nm: float, seconds: float = 120.0) -> None:  # noqa: ANN001
    """Let the running trial walk until the loop has made ``updates`` adaptation updates
    and commanded over ``torque_nm`` (what the test asserts of the trial's summary; a
    fixed 25 s used to be waited). Returns early if the trial ends (a fault: the caller
    reads it)."""
    deadline, peak = time.monotonic() + seconds, 0.0
    while time.monotonic() < deadline:
        st = c.get("/api/status").json()
        if st["trial"] is None:
            return
        latest = st.get("latest") or {}
        peak = max([peak, *(abs(v) for v in latest.get("torque_nm") or ())])
        if latest.get("loop", {}).get("updates", 0) >= updates and peak > torque_nm:
            return
        time.sleep(0.3)


def _assisted_trial(c, sess: int) -> dict:  # noqa: ANN001
    # No heel_strikes in the body: the lab's configured source (kinematic) must hold.
    trial = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
    assert trial.status_code == 201, trial.text
    assert trial.json()["heel_strikes"] == "kinematic"
    _assisting(c, updates=3, torque_nm=1.0)
    r = c.post(f"/api/trials/{trial.json()['id']}/stop")
    if r.status_code == 409:  # it had already ended (a fault): read it
        r = c.get(f"/api/trials/{trial.json()['id']}")
    body: dict = r.json()
    return body


def _clean_start(summary: dict) -> None:
    """No frame the runtime does not expect, and valid readings from the first tick."""
    assert summary["unknown_frames"] == {} and summary["unknown_frames_seen"] == 0
    for side in ("left", "right"):
        assert "non_finite" not in summary["inputs"][side], summary["inputs"]
    assert not any("non_finite" in line for line in summary["log"]), summary["log"]


def _hw_check(config: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "hw", "check", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, HIPEXO_TOKEN=TOKEN),
    )


def test_a_visit_on_the_can_path_against_the_simulated_device(
    tmp_path: Path, sim_device: int
) -> None:
    srv = _serve(tmp_path, LAB.format(port=sim_device))
    try:
        check = _hw_check(tmp_path / "lab.toml")
        assert check.returncode == 0, check.stdout + check.stderr
        with srv.client() as c:
            st = _wait_idle(c)
            assert st["device"] == {"kind": "can", "available": True, "reason": None}
            sid = c.post("/api/subjects", json={"code": "LAB-1"}).json()["id"]
            sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()["id"]
            zero = c.post(f"/api/sessions/{sess}/zero")
            assert zero.status_code == 200, zero.text
            z = zero.json()
            done = _assisted_trial(c, sess)
            assert done["state"] == "completed", (done.get("fault"), done.get("summary"))
            summary = done["summary"]
            # Its cause was a first import mid-trial (scipy.signal, 1.2 s at the first
            # kinematic update), past the motors' watchdog: motor_silent.
            assert summary["loop"]["imported_during_trial"] == []
            assert summary["adaptation"]["updates"] >= 3
            assert summary["process"]["simulator_loaded"] == []  # the lab's path
            assert summary["max_abs_torque_nm"] > 1.0
            assert summary["posture_checked"]  # the visit's first enable: standing, checked
            _clean_start(summary)
            # At once, the patient walking on: the motors' position was followed since
            # the last trial, so no posture check (it would refuse a walking hip).
            transparent = c.post(
                f"/api/sessions/{sess}/trials",
                json={
                    "task": "LG",
                    "speed_mps": 1.0,
                    "heel_strikes": "kinematic",
                    "assist": False,
                },
            )
            assert transparent.status_code == 201, transparent.text
            assert transparent.json()["assist"] is False
            time.sleep(6.0)
            t2 = c.post(f"/api/trials/{transparent.json()['id']}/stop").json()
            assert t2["state"] == "completed", t2
            assert t2["summary"]["posture_checked"] is None
            _clean_start(t2["summary"])
            r = c.get(f"/api/recordings/{t2['recording_id']}/download")
            path = tmp_path / "transparent.mcap"
            path.write_bytes(r.content)
            torques = np.array(
                [[m["left_nm"], m["right_nm"]] for _, m in read_recording(path)["/torque/command"]]
            )
            assert len(torques) > 300 and np.all(torques == 0.0)
            meta = read_metadata(path)
            assert meta["zero_offsets_deg"] == f"[{z['left_deg']}, {z['right_deg']}]"
            assert meta["assist"] == "false"
    finally:
        srv.stop()


def _wait(what: str, ok, seconds: float) -> float:  # noqa: ANN001
    """Poll ``ok()`` until true; the seconds it took (AssertionError naming ``what``)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if ok():
            return time.monotonic() - t0
        time.sleep(0.1)
    raise AssertionError(f"{what} within {seconds:.0f} s")


def test_a_lost_bus_is_named_and_the_device_comes_back(tmp_path: Path) -> None:
    """``hipexo sim-device`` killed mid-trial (an unplugged adapter, a crashed socketcand):
    ``bus_lost`` at once, torque zero, loop statistics kept, the recording finished; the
    device unavailable, then available again once a device listens on the port; a
    foreign frame on the bus named by id; a power cycle that moves a motor by a rotor turn
    refused by the posture check."""
    port = free_port()
    device = _start_device(tmp_path, port)
    srv = _serve(tmp_path, LAB.format(port=port))
    try:
        with srv.client() as c:
            _wait_idle(c)
            sid = c.post("/api/subjects", json={"code": "LAB-3"}).json()["id"]
            sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()["id"]
            assert c.post(f"/api/sessions/{sess}/zero").status_code == 200
            trial = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            assert trial.status_code == 201, trial.text
            tid = trial.json()["id"]
            time.sleep(2.0)
            foreign = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
            for _ in range(4):
                foreign.send(
                    can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
                )
                time.sleep(0.05)
            foreign.shutdown()
            time.sleep(2.0)
            killed_at = time.time()
            device.send_signal(signal.SIGKILL)
            device.wait(10)

            def ended() -> bool:
                return bool(c.get(f"/api/trials/{tid}").json()["state"] != "running")

            _wait("the trial ends after the bus is lost", ended, 20.0)
            done = c.get(f"/api/trials/{tid}").json()
            assert done["state"] == "faulted" and done["fault"].startswith("bus_lost: "), done
            assert done["summary"]["fault_kind"] == "bus_lost"
            summary = done["summary"]
            assert summary["loop"]["ticks"] > 200 and summary["loop"]["period_hist"]
            assert summary["unknown_frames"] == {"0x123": 4}
            recordings = data_files(tmp_path)
            assert recordings == ["trial-000001.mcap"], recordings  # finished, no .part
            rec = read_recording(tmp_path / "data" / "recordings" / "trial-000001.mcap")
            fault_ns = next(t for t, m in rec["/log"] if "bus_lost" in m["message"])
            # The first send after the kill fails (measured 0.6 ms alone, 59-130 ms on
            # the loaded shared host); the ceiling is far above, for the host's load.
            assert fault_ns / 1e9 - killed_at < 1.0
            after = [m for t, m in rec["/torque/command"] if t > fault_ns]
            assert after and all(m["left_nm"] == m["right_nm"] == 0.0 for m in after)

            def available() -> bool:
                return bool(c.get("/api/status").json()["device"]["available"])

            _wait("the device shown unavailable", lambda: not available(), 5.0)
            assert c.get("/api/status").json()["phase"] == "unavailable"
            device = _start_device(tmp_path, port)
            _wait("the device shown available again", available, 8.0)  # measured: ~1-2 s
            # A new connection: the posture is checked again (the patient stands).
            again = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            assert again.status_code == 201, again.text
            time.sleep(3.0)
            stopped = c.post(f"/api/trials/{again.json()['id']}/stop").json()
            assert stopped["state"] == "completed", stopped
            assert "connection" in stopped["summary"]["posture_checked"]
            # Power-cycled (SIGUSR1), the left output comes back a rotor turn off.
            time.sleep(1.0)
            device.send_signal(signal.SIGUSR1)
            time.sleep(1.5)
            refused = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            assert refused.status_code == 503, refused.text
            detail = refused.json()["detail"]
            assert "position_offset" in detail and "left hip reads +" in detail, detail
            assert "while asked" in detail, detail
    finally:
        srv.stop()
        device.terminate()
        device.wait(20)


def data_files(tmp_path: Path) -> list[str]:
    """The recordings (finished or not) in the data dir; not the disk reserve or the
    outcome sidecars beside them."""
    folder = tmp_path / "data" / "recordings"
    return sorted(p.name for p in folder.iterdir() if ".mcap" in p.name)


def test_a_missing_bus_is_named_and_the_server_still_serves(tmp_path: Path) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(NO_BUS)
    t0 = time.monotonic()
    check = _hw_check(cfg)
    assert time.monotonic() - t0 < 10.0
    assert check.returncode != 0 and "can0" in check.stdout + check.stderr
    srv = _serve(tmp_path, NO_BUS)
    try:
        with srv.client() as c:
            st = _wait_idle(c)
            assert st["device"]["available"] is False and "can0" in st["device"]["reason"]
            sid = c.post("/api/subjects", json={"code": "LAB-2"}).json()["id"]
            sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()["id"]
            t0 = time.monotonic()
            r = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            assert time.monotonic() - t0 < 10.0
            assert r.status_code == 503 and "can0" in r.json()["detail"]
            # Records stay usable.
            assert c.get(f"/api/subjects/{sid}").status_code == 200
            st = c.get("/api/status").json()
            assert st["trial"] is None and st["processes"]["controller"]["alive"]
    finally:
        srv.stop()
