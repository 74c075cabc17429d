"""Start and E-STOP latency through a real clinic server (part of ``hipexo bench``).

Starts ``hipexo serve`` on free ports of 127.0.0.1 with a temporary data directory,
creates a subject and a visit, then repeats: ``POST /api/sessions/{id}/trials`` (timed to
its answer), the trial's ``summary.start.first_tick_ms`` (from the request to the loop's
first tick), a stop. It also times ``POST /api/estop`` against a running trial and
while idle. Reported as p50 / p90 / max; nothing here passes or fails.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

TOKEN = "bench-token-0123456789-abcdefghijklmnop"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _server(data_dir: Path, config: str | None) -> Iterator[Any]:
    import httpx

    port = _free_port()
    env = dict(os.environ, HIPEXO_TOKEN=TOKEN)
    env.pop("HIPEXO_DATABASE_URL", None)
    cmd = [sys.executable, "-m", "app.cli", "serve", "--data-dir", str(data_dir)]
    cmd += ["--api-port", str(port), "--dashboard-port", str(_free_port())]
    if config:
        cmd += ["--config", config]
    log = (data_dir / "server.log").open("ab")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    client = httpx.Client(
        base_url=f"http://127.0.0.1:{port}",
        headers={"Authorization": f"Bearer {TOKEN}"},
        timeout=60.0,
    )
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if client.get("/api/status").json().get("phase") == "idle":
                    break
            if proc.poll() is not None:
                raise RuntimeError("the server exited; see " + str(data_dir / "server.log"))
            time.sleep(0.3)
        yield client
    finally:
        client.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _spread(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p90": None, "max": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {
        "p50": round(float(np.percentile(a, 50)), 1),
        "p90": round(float(np.percentile(a, 90)), 1),
        "max": round(float(a.max()), 1),
        "n": len(values),
    }


def bench_start(starts: int = 6, walk_s: float = 2.0, config: str | None = None) -> dict[str, Any]:
    """Repeated trial starts through the API; E-STOP answer times."""
    answer_ms: list[float] = []
    first_tick_ms: list[float] = []
    estop_running_ms: list[float] = []
    estop_idle_ms: list[float] = []
    phases: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp, _server(Path(tmp), config) as c:
        sid = c.post("/api/subjects", json={"code": "BENCH-1"}).json()["id"]
        sess = c.post(f"/api/subjects/{sid}/sessions", json={"resume": False}).json()["id"]
        for k in range(starts):
            t0 = time.perf_counter()
            r = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
            answer_ms.append((time.perf_counter() - t0) * 1e3)
            if r.status_code != 201:
                raise RuntimeError(f"start {k} answered {r.status_code}: {r.text}")
            trial = r.json()["id"]
            time.sleep(walk_s)
            if k == starts - 1:
                t0 = time.perf_counter()
                c.post("/api/estop")
                estop_running_ms.append((time.perf_counter() - t0) * 1e3)
                time.sleep(1.0)
                t0 = time.perf_counter()
                c.post("/api/estop")
                estop_idle_ms.append((time.perf_counter() - t0) * 1e3)
                c.post("/api/estop/clear")
                body = c.get(f"/api/trials/{trial}").json()
            else:
                body = c.post(f"/api/trials/{trial}/stop").json()
            start = (body.get("summary") or {}).get("start", {})
            tick = start.get("first_tick_ms")
            if tick is not None:
                first_tick_ms.append(float(tick))
            for key, value in start.items():
                if key != "first_tick_ms" and isinstance(value, int | float):
                    phases.setdefault(key, []).append(float(value))
    return {
        "answer_ms": _spread(answer_ms),
        "first_tick_ms": _spread(first_tick_ms),
        "phases_ms": {k: _spread(v)["p50"] for k, v in phases.items()},
        "estop_answer_ms": {"running": _spread(estop_running_ms), "idle": _spread(estop_idle_ms)},
    }


def bench_serve_load(
    duration_s: float = 60.0, parallel: int = 200, config: str | None = None
) -> dict[str, Any]:
    """One trial of ``duration_s`` through ``hipexo serve`` while ``parallel`` clients ask
    ``GET /api/status`` back to back: the loop's missed deadlines and the motors'
    watchdog trips (each a 50 ms gap in the torque commands) in that trial."""
    import threading

    import httpx

    with tempfile.TemporaryDirectory() as tmp, _server(Path(tmp), config) as c:
        sid = c.post("/api/subjects", json={"code": "BENCH-LOAD"}).json()["id"]
        sess = c.post(f"/api/subjects/{sid}/sessions", json={"resume": False}).json()["id"]
        r = c.post(f"/api/sessions/{sess}/trials", json={"task": "LG", "speed_mps": 1.0})
        if r.status_code != 201:
            raise RuntimeError(f"the loaded trial's start answered {r.status_code}: {r.text}")
        trial = r.json()["id"]
        done = threading.Event()
        counts = {"requests": 0, "errors": 0}
        lock = threading.Lock()

        def ask() -> None:
            n = errors = 0
            with httpx.Client(base_url=c.base_url, headers=c.headers, timeout=30.0) as own:
                while not done.is_set():
                    try:
                        ok = own.get("/api/status").is_success
                    except httpx.HTTPError:
                        ok = False
                    n += 1
                    errors += not ok
            with lock:
                counts["requests"] += n
                counts["errors"] += errors

        threads = [threading.Thread(target=ask, daemon=True) for _ in range(parallel)]
        for t in threads:
            t.start()
        done.wait(duration_s)
        done.set()
        for t in threads:
            t.join(60.0)
        body = c.post(f"/api/trials/{trial}/stop").json()
    summary = body.get("summary") or {}
    loop = summary.get("loop") or {}
    trips = (summary.get("device") or {}).get("watchdog_timeouts") or []
    return {
        "duration_s": duration_s,
        "parallel": parallel,
        "requests": counts["requests"],
        "errors": counts["errors"],
        "ticks": loop.get("ticks"),
        "missed_deadlines": loop.get("missed_deadlines"),
        "missed_unexplained": loop.get("missed_unexplained"),
        "period_jitter_p99_ms": loop.get("period_jitter_p99_ms"),
        "watchdog_trips": len(trips) if isinstance(trips, list) else trips,
        "scheduling": loop.get("scheduling"),
        "adaptation_latency_ms": (summary.get("adaptation") or {}).get("latency_ms"),
        "adaptation_stages_ms": (summary.get("adaptation") or {}).get("stages_ms"),
        "miss_causes": loop.get("miss_causes"),
    }
