"""One server per data dir, stopped by its service manager, E-STOP under a flood (issue 27).

Each fault is injected into a real ``hipexo serve`` with a trial running: a second server
on the same data dir, the group signal systemd and ``timeout`` send, and 1,100 half-open
connections at a descriptor limit of 1,024.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from controller.recording.recorder import read_recording
from tests.app.conftest import TOKEN, Server, free_port, wait_until

pytestmark = pytest.mark.slow

#: Every stop ends within this, the whole process group included (the issue's bound).
STOP_BOUND_S = 10.0


def _server(tmp_path: Path, **popen: Any) -> Server:
    data = tmp_path / "data"
    data.mkdir()
    return Server(data, f"sqlite:///{data / 'hipexo.db'}", popen=popen)


@contextlib.contextmanager
def _started(srv: Server) -> Iterator[Server]:
    srv.start(timeout_s=240)
    try:
        yield srv
    finally:
        if srv.proc is not None:  # a failed test: never leave a server behind
            with contextlib.suppress(ProcessLookupError):
                if srv.popen.get("start_new_session"):
                    os.killpg(srv.proc.pid, signal.SIGKILL)
                else:
                    srv.proc.kill()
            srv.proc.wait(10)
            srv.proc = None


def _start_trial(c: httpx.Client, code: str) -> dict[str, Any]:
    sid = c.post("/api/subjects", json={"code": code}).json()["id"]
    sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()
    r = c.post(f"/api/sessions/{sess['id']}/trials", json={"task": "LG", "speed_mps": 1.0})
    assert r.status_code == 201, r.text
    trial: dict[str, Any] = r.json()
    wait_until(
        "the trial's first samples",
        lambda: (c.get("/api/status").json()["latest"] or {}).get("t_s"),
        60,
    )
    return trial


def _hipexo(*args: str, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, HIPEXO_TOKEN=TOKEN)
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout_s,
    )


def _alive(pid: int) -> bool:
    try:
        state = next(
            line.split()[1]
            for line in Path(f"/proc/{pid}/status").read_text().splitlines()
            if line.startswith("State:")
        )
    except (OSError, StopIteration):
        return False
    return "Z" not in state


def _group(pgid: int) -> set[int]:
    """Every live process of the process group ``pgid`` (from /proc)."""
    found = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                fields = stat[stat.rindex(")") + 2 :].split()
            except (OSError, ValueError):
                continue
            if int(fields[2]) == pgid and _alive(int(d.name)):
                found.add(int(d.name))
    return found


def _db_trial(data: Path, trial_id: int) -> tuple[str, str | None]:
    with contextlib.closing(sqlite3.connect(data / "hipexo.db")) as db:
        state, fault = db.execute(
            "SELECT state, fault FROM trials WHERE id = ?", (trial_id,)
        ).fetchone()
    return str(state), fault


def test_a_second_server_on_the_data_dir_is_refused_and_the_running_trial_is_untouched(
    tmp_path: Path,
) -> None:
    """Before: B started, aborted A's running trial and "recovered" its live ``.part``."""
    with _started(_server(tmp_path)) as a, a.client() as c:
        trial = _start_trial(c, "LOCK-1")
        part = a.data_dir / "recordings" / f"trial-{trial['id']:06d}.mcap.part"
        assert part.exists()
        pid = str(a.proc.pid if a.proc else "")
        # A second server, other ports, same data dir: refused, naming A's pid.
        b = _hipexo(
            "serve",
            "--data-dir",
            str(a.data_dir),
            "--api-port",
            str(free_port()),
            "--dashboard-port",
            str(free_port()),
        )
        assert b.returncode == 2, b.stdout + b.stderr
        assert f"in use by hipexo serve (API port {a.port}) (pid {pid})" in b.stderr
        assert "Traceback" not in b.stderr
        # A restore into it and a writing db command: refused the same way.
        archive = tmp_path / "any.tar"
        archive.write_bytes(b"")
        for args in (("restore", str(archive)), ("db", "upgrade")):
            r = _hipexo(*args, "--data-dir", str(a.data_dir))
            assert r.returncode == 2 and f"(pid {pid})" in r.stderr, (args, r.stderr)
        # The live recording: refused, naming the process that writes it.
        ctrl = c.get("/api/status").json()["processes"]["controller"]["pid"]
        r = _hipexo("recover", str(part))
        assert r.returncode == 2 and f"being written by process {ctrl}" in r.stderr, r.stderr
        assert not (a.data_dir / "recordings" / f"trial-{trial['id']:06d}.mcap").exists()
        # A's trial ran on, assisted, and ends normally with its whole recording.
        elapsed = c.get("/api/status").json()["trial"]["elapsed_s"]
        time.sleep(1.0)
        assert c.get("/api/status").json()["trial"]["id"] == trial["id"]
        stopped = c.post(f"/api/trials/{trial['id']}/stop")
        assert stopped.status_code == 200 and stopped.json()["state"] == "completed"
        rec = read_recording(a.data_dir / "recordings" / f"trial-{trial['id']:06d}.mcap")
        ticks = rec["/hip/angles"]
        span_s = (ticks[-1][0] - ticks[0][0]) / 1e9
        assert span_s >= elapsed, f"recording spans {span_s:.1f} s of a {elapsed:.1f} s trial"
        assert not part.exists()
    # Once A has ended, its data dir is free again.
    r = _hipexo("db", "upgrade", "--data-dir", str(a.data_dir))
    assert r.returncode == 0, r.stderr


def _stop_group_and_wait(srv: Server, sig: signal.Signals, group: bool) -> float:
    assert srv.proc is not None
    pgid = os.getpgid(srv.proc.pid)
    members = _group(pgid)
    assert len(members) >= 4, f"the server's processes were not found: {members}"
    t0 = time.monotonic()
    if group:
        os.killpg(pgid, sig)  # kill -TERM -- -PGID: what systemd's stop and timeout do
    else:
        srv.proc.send_signal(sig)
    rc = srv.proc.wait(60)
    deadline = t0 + 60
    while _group(pgid) & members and time.monotonic() < deadline:
        time.sleep(0.05)
    took = time.monotonic() - t0
    srv.proc = None
    assert not _group(pgid) & members, "processes of the server outlived it"
    assert rc == 0, f"exit status {rc} after a graceful stop"
    return took


def test_the_group_signal_of_a_service_manager_ends_an_idle_server_within_10_s(
    tmp_path: Path,
) -> None:
    """Before: SIGTERM to the group hung the server for good (3 of 3), idle or not."""
    with _started(_server(tmp_path, start_new_session=True)) as srv, srv.client() as c:
        wait_until("the runtime", lambda: c.get("/api/status").json()["phase"] == "idle", 240)
        took = _stop_group_and_wait(srv, signal.SIGTERM, group=True)
    print(f"idle, SIGTERM to the group: every process ended in {took:.1f} s")
    assert took <= STOP_BOUND_S, f"the group's SIGTERM took {took:.1f} s"
    assert "Application shutdown complete" in srv.log_path.read_text()


@pytest.mark.parametrize(
    ("sig", "group"), [(signal.SIGTERM, True), (signal.SIGINT, False)], ids=["group-TERM", "INT"]
)
def test_a_stop_signal_mid_trial_fades_records_and_keeps_the_outcome(
    tmp_path: Path, sig: signal.Signals, group: bool
) -> None:
    with _started(_server(tmp_path, start_new_session=True)) as srv, srv.client() as c:
        trial = _start_trial(c, f"STOP-{sig.name}")
        took = _stop_group_and_wait(srv, sig, group=group)
    print(f"mid-trial, {sig.name} to the {'group' if group else 'server'}: ended in {took:.1f} s")
    assert took <= STOP_BOUND_S, f"{sig.name} mid-trial took {took:.1f} s"
    state, fault = _db_trial(srv.data_dir, trial["id"])
    assert state == "completed", (state, fault)
    rec = srv.data_dir / "recordings" / f"trial-{trial['id']:06d}.mcap"
    torque = read_recording(rec)["/torque/command"]
    assert torque and abs(torque[-1][1]["left_nm"]) < 1e-9 and abs(torque[-1][1]["right_nm"]) < 1e-9
    assert not rec.with_name(rec.name + ".part").exists()


def _limit_descriptors() -> None:
    """The server's soft and hard RLIMIT_NOFILE at 1,024 (raising cannot help it then)."""
    resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))


def _half_open(port: int, n: int) -> list[socket.socket]:
    """``n`` TCP connections to ``port`` that never send a byte."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < n + 200:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, n + 1000), hard))
    out = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            s.connect(("127.0.0.1", port))
        out.append(s)
    return out


def test_estop_latches_through_the_control_socket_during_a_descriptor_flood(
    tmp_path: Path,
) -> None:
    """Before: with 1,100 half-open connections at a soft limit of 1,024, ``POST
    /api/estop`` got no answer in 5 s, took effect after 19 s, the dashboard port was
    unreachable and the log grew by 169,973 lines in 40 s."""
    srv = _server(tmp_path, start_new_session=True, preexec_fn=_limit_descriptors)
    with _started(srv), srv.client() as c:
        trial = _start_trial(c, "FLOOD-1")
        log_before = len(srv.log_path.read_text().splitlines())
        flood = _half_open(srv.port, 1100)
        try:
            time.sleep(2.0)  # the server has accepted what it takes of them
            r = _hipexo("estop", "--data-dir", str(srv.data_dir))
            assert r.returncode == 0, r.stderr
            assert f"E-STOP latched (trial {trial['id']} aborted)" in r.stdout, r.stdout
            took_ms = float(r.stdout.rsplit(" in ", 1)[1].split(" ms")[0])
            print(f"E-STOP through the control socket under the flood: {took_ms:.1f} ms")
            # The round trip to the latch (generous on a loaded machine; ms measured).
            assert took_ms < 1000, r.stdout
            # The dashboard port still answers meanwhile: the flood is shed per port.
            d = httpx.get(f"http://127.0.0.1:{srv.dashboard_port}/", timeout=10)
            assert d.status_code in (200, 302, 303, 307, 401, 403), d.status_code
        finally:
            for s in flood:
                s.close()
        t = wait_until(
            "the trial to end aborted",
            lambda: (x := c.get(f"/api/trials/{trial['id']}").json())["state"] != "running" and x,
            60,
        )
        assert t["state"] == "aborted", t
        assert c.get("/api/status").json()["estop"]["latched"]
        rec = read_recording(srv.data_dir / "recordings" / f"trial-{trial['id']:06d}.mcap")
        last = rec["/torque/command"][-1][1]
        assert abs(last["left_nm"]) < 1e-9 and abs(last["right_nm"]) < 1e-9
        text = srv.log_path.read_text()
        grew = len(text.splitlines()) - log_before
        assert grew < 200, f"the log grew by {grew} lines during the flood"
        assert "Too many open files" not in text  # the cap and backlog shed it first
        assert "descriptor limit 1024 (already the hard limit)" in text
        # A second signal forces the stop: E-STOP, children killed, exit status 1.
        assert srv.proc is not None
        pgid = os.getpgid(srv.proc.pid)
        members = _group(pgid)
        t0 = time.monotonic()
        os.killpg(pgid, signal.SIGTERM)
        time.sleep(0.2)
        os.killpg(pgid, signal.SIGTERM)
        rc = srv.proc.wait(30)
        srv.proc = None
        wait_until("every process to end", lambda: not _group(pgid) & members, 30)
        assert time.monotonic() - t0 <= STOP_BOUND_S
        assert rc == 1, rc
        assert "a second SIGTERM during the stop: forcing the stop" in srv.log_path.read_text()


UNIT = Path(__file__).resolve().parents[2] / "configs" / "systemd" / "hipexo.service"


def test_the_systemd_unit_stops_the_way_these_tests_stop_the_server(tmp_path: Path) -> None:
    """The shipped unit signals the whole group (what the tests above send), gives the
    server longer than its own forced-stop deadline, and starts a valid ``serve``."""
    import configparser
    import shlex
    import shutil

    from app.cli import build_parser
    from app.serving import STOP_DEADLINE_S

    unit = configparser.ConfigParser(strict=True, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(UNIT)
    service = unit["Service"]
    assert service["KillMode"] == "control-group" and service["KillSignal"] == "SIGTERM"
    assert float(service["TimeoutStopSec"]) > STOP_DEADLINE_S
    exe, *argv = shlex.split(service["ExecStart"])
    assert exe.endswith("/hipexo")
    args = build_parser().parse_args(argv)
    assert args.command == "serve" and args.data_dir and args.api_port != args.dashboard_port
    if shutil.which("systemd-analyze"):
        copy = tmp_path / "hipexo.service"
        copy.write_text(UNIT.read_text().replace(exe, str(Path(sys.executable).parent / "hipexo")))
        r = subprocess.run(
            ["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60
        )
        said = r.stdout + r.stderr
        assert r.returncode == 0 and "ignoring" not in said.lower(), said
