"""No outcome, recording or personalization is ever lost (issue 18, item 3).

Each fault is injected into a real ``hipexo serve`` at the moment it hurts: the data
filesystem fills while a trial records, another process holds the database locked across
a Stop, the database is truncated or overwritten with garbage beside its recordings. The
backup is restored into a new data dir and served again.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import random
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
from tests.app.conftest import TOKEN, Server
from tests.app.test_faults import _wait

pytestmark = pytest.mark.slow
#: A generous ceiling for a server to come up on a loaded 2-core host (typically 5-20 s).
START_S = 240.0


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _visit(c: httpx.Client, code: str) -> tuple[int, int]:
    sid = c.post("/api/subjects", json={"code": code}).json()["id"]
    sess = c.post(f"/api/subjects/{sid}/sessions", json={}).json()["id"]
    return sid, sess


def _start(c: httpx.Client, sess: int) -> dict[str, Any]:
    """A started trial. A start the loaded host made miss a motor's reply deadline (503,
    the device) is tried again: these tests are about storage, not about timing."""
    # Assisting from the first strides (the assist gate's start-up hold is tested on its
    # own): a storage fault must meet torque to fade.
    body = {"task": "LG", "speed_mps": 1.0, "assist_gating": False}
    for _ in range(3):
        r = c.post(f"/api/sessions/{sess}/trials", json=body)
        if r.status_code != 503 or "database" in r.text:
            break
        time.sleep(3.0)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def _assisting(c: httpx.Client, seconds: float = 30.0) -> None:
    """Wait until the loop has run a while (torque faded in)."""
    _wait(
        lambda: (
            (c.get("/api/status").json().get("latest") or {}).get("loop", {}).get("ticks", 0) > 150
        ),
        seconds,
        "the loop to tick",
    )


@contextlib.contextmanager
def _serving(
    data: Path, *, args: list[str] | None = None, log: Path | None = None
) -> Iterator[Server]:
    srv = Server(data, f"sqlite:///{data / 'hipexo.db'}", args, log_path=log)
    srv.start(timeout_s=START_S)
    try:
        yield srv
    finally:
        srv.stop()


def _serve_refusal(data: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """``hipexo serve`` that is expected to refuse: its exit and output."""
    env = dict(os.environ, HIPEXO_TOKEN=TOKEN)
    env.pop("HIPEXO_DATABASE_URL", None)
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--data-dir", str(data), "--api-port", "1"]
        + list(extra),
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


# --------------------------------------------------------------------------- a full disk


@pytest.fixture
def small_filesystem(tmp_path: Path) -> Iterator[Path]:
    """A 32 MB tmpfs as the data dir: a disk that really fills (mounting needs root)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=32m,mode=0700", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small file system here ({done.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(directory: Path) -> int:
    """Write a file until the file system is full; the bytes written."""
    n = 0
    block = b"\0" * (64 * 1024)
    with contextlib.suppress(OSError), (directory / "filler.bin").open("wb") as fh:
        while True:
            fh.write(block)
            fh.flush()
            n += len(block)
    return n


def test_disk_full_mid_trial_faults_storage_fades_and_stores_the_outcome(
    small_filesystem: Path, tmp_path: Path
) -> None:
    data = small_filesystem / "data"
    cfg = tmp_path / "small.toml"
    # A trial needs 1 MB + 60 s x 40 kB/s = 3.3 MB free; 4 MB are held in reserve.
    cfg.write_text(
        (Path("configs/hipexo.toml").read_text())
        .replace("max_trial_s = 14400.0", "max_trial_s = 60.0")
        .replace("min_free_mb = 64.0", "min_free_mb = 1.0")
        .replace("reserve_mb = 8.0", "reserve_mb = 4.0")
    )
    data.mkdir()
    log = tmp_path / "server.log"
    with _serving(data, args=["--config", str(cfg)], log=log) as srv, srv.client() as c:
        sid, sess = _visit(c, "DISK-1")
        trial = _start(c, sess)
        _assisting(c)
        assert (data / "recordings" / ".hipexo-reserve").stat().st_size == 4 * 1024 * 1024
        filled = _fill(small_filesystem)
        assert filled > 0
        t = _wait(
            lambda: (x := c.get(f"/api/trials/{trial['id']}").json())["state"] != "running" and x,
            20,
            "the trial to end on the full disk",
        )
        assert t["state"] == "faulted", t
        assert t["fault"].startswith("storage"), t["fault"]
        assert t["summary"]["fault_kind"] == "storage"
        assert "No space left" in t["fault"]
        assert t["not_stored"] is None  # in the database, not only in its sidecar
        assert t["summary"]["loop"]["ticks"] > 150  # the outcome, with the loop's statistics
        assert t["recording_id"] is not None
        # The recording is finished at its last flush and readable; torque faded to zero.
        rec = data / "recordings" / f"trial-{trial['id']:06d}.mcap"
        assert not (data / "recordings" / f"trial-{trial['id']:06d}.mcap.part").exists()
        topics = read_recording(rec)
        cmds = [(p["left_nm"], p["right_nm"]) for _, p in topics["/torque/command"]]
        times = [ns for ns, _ in topics["/torque/command"]]
        assert len(cmds) > 100
        assert max(abs(v) for cmd in cmds for v in cmd if v is not None) > 0.5  # it assisted
        # A snapshot of the replay buffer was stored with the trial.
        buf = c.get(f"/api/subjects/{sid}/buffer").json()
        assert buf["snapshot_id"] is not None
        # A stop of the ended trial does not claim it runs; a start while full is 507.
        r = c.post(f"/api/trials/{trial['id']}/stop")
        assert r.status_code == 409
        r = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
        assert r.status_code == 507, r.text
        assert str(data / "recordings") in r.json()["detail"]
        assert "MB free" in r.json()["detail"]
        # The fault is named on the page's status.
        assert any("storage" in f["message"] for f in c.get("/api/status").json()["faults"])
    # What reached the motors faded: the end of the trial follows the cut in the file (the
    # failed chunk, at most one flush, is the gap), its last command is zero and no step
    # between two consecutive ticks exceeds the slew limit (400 N·m/s at 100 Hz).
    assert cmds[-1] == (0.0, 0.0)
    ticks = list(zip(times, cmds, strict=True))
    steps = [
        max(abs(b[i] - a[i]) for i in range(2))
        for (ta, a), (tb, b) in zip(ticks, ticks[1:], strict=False)
        if tb - ta < 15_000_000 and None not in a + b
    ]
    assert len(steps) > 100 and max(steps) <= 400.0 / 100.0 + 1e-6
    gaps = [(tb - ta) / 1e6 for ta, tb in zip(times, times[1:], strict=False)]
    assert max(gaps) < 1500.0  # the cut lost at most the last flush interval and a tick


# --------------------------------------------------------------------------- a locked database


def _hold_exclusive(db: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(db, timeout=0.1, isolation_level=None)
    conn.execute("BEGIN EXCLUSIVE")
    return conn


def test_a_locked_database_across_a_stop_keeps_the_outcome_and_applies_it_later(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    db = data / "hipexo.db"
    # Binning from the first update on (not after 4 per side, about 20 s of walking), and a
    # locked write given up after 0.5 s (not 5 s): each refused write below waits that long.
    cfg = tmp_path / "lock.toml"
    cfg.write_text(
        (Path("configs/hipexo.toml").read_text())
        .replace("binning_after_updates = 4", "binning_after_updates = 1")
        .replace("database_busy_timeout_s = 5.0", "database_busy_timeout_s = 0.5")
    )
    with _serving(data, args=["--config", str(cfg)]) as srv, srv.client() as c:
        sid, sess = _visit(c, "LOCK-1")
        trial = _start(c, sess)
        # The replay buffer has bins, so the stored snapshot must carry them.
        _wait(
            lambda: (c.get("/api/status").json().get("latest_update") or {}).get("bins", 0) >= 1,
            180,
            "the replay buffer's first bin",
        )
        lock = _hold_exclusive(db)
        try:
            r = c.post(f"/api/trials/{trial['id']}/stop")
            # Never 200 with a running trial: 202, the outcome as its sidecar holds it.
            assert r.status_code == 202, r.text
            body = r.json()
            assert body["state"] == "completed"
            assert "locked" in body["not_stored"]
            assert body["summary"]["loop"]["ticks"] > 100
            sidecar = data / "recordings" / f"trial-{trial['id']:06d}.outcome.json"
            assert sidecar.exists()
            # A start while the database cannot be written: 503 with a sentence.
            r = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            assert r.status_code == 503, r.text
            assert "database" in r.json()["detail"] and "locked" in r.json()["detail"]
        finally:
            lock.execute("COMMIT")
            lock.close()
        t = _wait(
            lambda: (x := c.get(f"/api/trials/{trial['id']}").json())["not_stored"] is None and x,
            20,
            "the outcome to be stored once the lock is released",
        )
        assert t["state"] == "completed" and t["fault"] is None
        assert "locked" in t["summary"]["stored_late"]["because"]
        assert t["recording_id"] is not None
        buf = c.get(f"/api/subjects/{sid}/buffer").json()
        assert buf["bins"] >= 1  # the snapshot's bins, not 0

        # Second time: the lock is held until the server has stopped; the next start
        # stores the outcome with its true state (not "the server stopped").
        trial2 = _start(c, sess)
        _assisting(c)
        lock = _hold_exclusive(db)
        try:
            r = c.post(f"/api/trials/{trial2['id']}/stop")
            assert r.status_code == 202 and r.json()["state"] == "completed"
            srv.stop()
        finally:
            lock.execute("COMMIT")
            lock.close()
        srv.start(timeout_s=START_S)
        with srv.client() as c2:
            t2 = c2.get(f"/api/trials/{trial2['id']}").json()
        assert t2["state"] == "completed", t2
        assert t2["fault"] is None
        assert t2["summary"]["loop"]["ticks"] > 100
        assert t2["recording_id"] is not None


# --------------------------------------------------------------------------- a lost database


def _one_trial(c: httpx.Client, code: str) -> int:
    _sid, sess = _visit(c, code)
    trial = _start(c, sess)
    _assisting(c)
    r = c.post(f"/api/trials/{trial['id']}/stop")
    assert r.status_code == 200, r.text
    return int(trial["id"])


def test_a_truncated_database_beside_recordings_is_refused_and_never_overwrites(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    with _serving(data) as srv, srv.client() as c:
        assert _one_trial(c, "LOST-1") == 1
    first = data / "recordings" / "trial-000001.mcap"
    before = _sha(first)
    db = data / "hipexo.db"
    os.truncate(db, 0)
    for extra in ("hipexo.db-wal", "hipexo.db-shm"):
        (data / extra).unlink(missing_ok=True)

    refused = _serve_refusal(data)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "lost" in refused.stderr and str(db) in refused.stderr
    assert "--new-database" in refused.stderr and "hipexo restore" in refused.stderr
    assert _sha(first) == before

    with _serving(data, args=["--new-database"]) as srv, srv.client() as c:
        assert _one_trial(c, "LOST-2") == 1  # a new database numbers from 1 again
    kept = list((data / "recordings").glob("lost-database-*/trial-000001.mcap"))
    assert len(kept) == 1 and _sha(kept[0]) == before  # the old recording, untouched
    assert _sha(first) != before  # the new trial 1 has its own file


def test_garbage_inside_the_database_is_refused_naming_the_file(tmp_path: Path) -> None:
    from app.db.migrate import upgrade

    data = tmp_path / "data"
    (data / "recordings").mkdir(parents=True)
    db = data / "hipexo.db"
    upgrade(f"sqlite:///{db}")
    with sqlite3.connect(db) as conn:  # some rows, so the file has pages to damage
        conn.execute("CREATE TABLE filler (x BLOB)")
        conn.executemany("INSERT INTO filler VALUES (?)", [(b"x" * 4000,) for _ in range(40)])
    rng = random.Random(18)
    with db.open("r+b") as fh:
        fh.seek(8192)
        fh.write(rng.randbytes(64 * 1024))
    refused = _serve_refusal(data)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert f"the database {db} is damaged" in refused.stderr
    assert "hipexo restore" in refused.stderr
    assert "Traceback" not in refused.stderr


# --------------------------------------------------------------------------- backup, restore


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop("HIPEXO_DATABASE_URL", None)
    cmd = [sys.executable, "-m", "app.cli", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)


def test_backup_while_serving_then_restore_into_a_new_data_dir(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    archive = tmp_path / "backup" / "hipexo.tar"
    with _serving(data) as srv, srv.client() as c:
        tid = _one_trial(c, "BACK-1")
        c.post("/api/subjects", json={"code": "BACK-2"})
        subjects = c.get("/api/subjects").json()
        done = _cli("backup", "--out", str(archive), "--data-dir", str(data))  # online
        assert done.returncode == 0, done.stderr
    originals = {p.name: _sha(p) for p in (data / "recordings").glob("trial-*.mcap")}
    assert f"trial-{tid:06d}.mcap" in originals

    # Restore refuses a data dir that is not empty, and a damaged archive.
    assert "not empty" in _cli("restore", str(archive), "--data-dir", str(data)).stderr
    damaged = tmp_path / "damaged.tar"
    raw = bytearray(archive.read_bytes())
    raw[-20000] ^= 0xFF  # inside the last member's data
    damaged.write_bytes(bytes(raw))
    bad = _cli("restore", str(damaged), "--data-dir", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "checksum" in bad.stderr, bad.stderr

    new = tmp_path / "restored"
    done = _cli("restore", str(archive), "--data-dir", str(new))
    assert done.returncode == 0, done.stderr
    with _serving(new) as srv, srv.client() as c:
        assert c.get("/api/subjects").json() == subjects
        t = c.get(f"/api/trials/{tid}").json()
        r = c.get(f"/api/recordings/{t['recording_id']}/download")
        assert r.status_code == 200
        assert hashlib.sha256(r.content).hexdigest() == originals[f"trial-{tid:06d}.mcap"]
    for name, sha in originals.items():
        assert _sha(new / "recordings" / name) == sha


def test_non_finite_numbers_in_a_body_are_422_naming_the_field(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    with _serving(data) as srv, srv.client() as c:
        _sid, sess = _visit(c, "INF-1")
        for raw in ("1e400", "-1e400", "NaN", "Infinity"):
            r = c.post(
                f"/api/sessions/{sess}/trials",
                content=f'{{"task": "LG", "speed_mps": {raw}}}',
                headers={"Content-Type": "application/json"},
            )
            assert r.status_code == 422, (raw, r.status_code, r.text)
            assert "speed_mps" in r.json()["detail"]
        r = c.post(
            f"/api/sessions/{sess}/direction-check",
            content='{"side": "left", "torque_nm": 1e400}',
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 422, r.text
        assert "torque_nm" in r.json()["detail"]
