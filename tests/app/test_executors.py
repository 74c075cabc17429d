"""Executors: the local pool and Ray give exactly the in-process results; failures named.

Every Ray here is started by the test (a local one through ``RayExecutor``, a cluster
through ``ray start --head --block`` on 127.0.0.1) and stopped by it; the last test
checks that no Ray process of this session outlived them.
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.cli import main
from app.executors import LOOPBACK_ENV, LocalExecutor, RayExecutor, make_executor
from controller.core.config import Config, load_config
from controller.research.evaluation import (
    ExecutorError,
    MethodTask,
    Study,
    SubjectOutcome,
    run_protocol,
)
from controller.research.protocol import Protocol, load_protocol

# Without importing ray here: it reads LOOPBACK_ENV when first imported (by the executor).
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs the 'cluster' extra (ray)"
)

TINY = Path(__file__).parent / "data" / "tiny.toml"
METHODS = ["no_replay", "manifold_replay"]


@pytest.fixture(scope="module")
def setup() -> tuple[Config, Protocol, Path]:
    cfg = load_config()
    return cfg, load_protocol(str(TINY), Path(".")), cfg.resolve(cfg.paths.models_dir)


def _flat(outcomes: list[SubjectOutcome]) -> list[tuple[Any, ...]]:
    """Every number and label a report is built from, in the outcome order."""
    rows = []
    for o in sorted(outcomes, key=lambda o: o.subject):
        rows.append((o.subject, o.simulated_s, {k: v.tolist() for k, v in o.latents.items()}))
        for r in o.runs:
            rows.append((r.method, r.case, r.rejected, len(r.latency_ms), r.update_time_s))
            for t in r.trials:
                rows.append(
                    (t.phase, t.task, t.pair, t.phase_rmse_pct, t.torque_rmse_nm, t.updates)
                    + (t.replayed_tasks,)
                )
    return rows


def _run(
    setup: tuple[Config, Protocol, Path], executor: Any, methods: list[str], **kw: Any
) -> list[SubjectOutcome]:
    cfg, protocol, models = setup
    return list(run_protocol(cfg, protocol, 2, 3, methods, models, executor, **kw))


@pytest.fixture(scope="module")
def in_process(setup: tuple[Config, Protocol, Path]) -> list[tuple[Any, ...]]:
    return _flat(_run(setup, None, METHODS))


@pytest.fixture(scope="module")
def local_ray() -> Iterator[RayExecutor]:
    """One Ray on this machine (2 CPUs, loopback only) for the tests of this module."""
    with RayExecutor(num_cpus=2) as ex:
        yield ex


def test_local_pool_gives_the_in_process_results(
    setup: tuple[Config, Protocol, Path], in_process: list[tuple[Any, ...]]
) -> None:
    seen: list[MethodTask] = []
    with LocalExecutor(workers=2) as ex:
        outs = list(
            run_protocol(
                *setup[:2], 2, 3, METHODS, setup[2], ex, on_task=lambda r: seen.append(r.task)
            )
        )
    assert _flat(outs) == in_process
    # One progress tick per subject x method.
    assert sorted((t.subject, t.method) for t in seen) == sorted(
        (s, m) for s in (3000, 3001) for m in METHODS
    )


def test_ray_gives_the_in_process_results_exactly(
    setup: tuple[Config, Protocol, Path],
    in_process: list[tuple[Any, ...]],
    local_ray: RayExecutor,
) -> None:
    assert local_ray.cpus() == 2
    assert _flat(_run(setup, local_ray, METHODS)) == in_process


def test_ray_with_one_subject_in_flight_at_a_time_gives_the_same_results(
    setup: tuple[Config, Protocol, Path],
    in_process: list[tuple[Any, ...]],
    local_ray: RayExecutor,
) -> None:
    one_at_a_time = RayExecutor(num_cpus=2, subjects_in_flight=1)  # joins the module's Ray
    with one_at_a_time:
        assert _flat(_run(setup, one_at_a_time, METHODS)) == in_process


def test_ray_carries_method_names_and_heel_strike_source_through(
    setup: tuple[Config, Protocol, Path], local_ray: RayExecutor
) -> None:
    methods = ["random_replay", "task_label_replay"]
    want = _flat(_run(setup, None, methods, heel_strikes="kinematic"))
    got = _flat(_run(setup, local_ray, methods, heel_strikes="kinematic"))
    assert got == want
    assert got != _flat(_run(setup, local_ray, methods))  # the source did change something


def test_ray_runs_many_configs_on_one_preparation(
    setup: tuple[Config, Protocol, Path], local_ray: RayExecutor
) -> None:
    from dataclasses import replace

    cfg, protocol, models = setup
    configs = [cfg, replace(cfg, adaptation=replace(cfg.adaptation, replay_k=1))]
    tasks = [MethodTask(c, 3000, "manifold_replay") for c in (0, 1)]
    study = Study(protocol, models)
    ray_res = {r.task: r for r in local_ray.run(study, configs, tasks)}
    local_res = {r.task: r for r in LocalExecutor(workers=1).run(study, configs, tasks)}
    assert set(ray_res) == set(tasks)
    for t in tasks:
        a, b = ray_res[t].runs, local_res[t].runs
        assert [x.trials for x in a] == [x.trials for x in b]
    # K differs between the cells, so the runs differ.
    assert ray_res[tasks[0]].runs[0].trials != ray_res[tasks[1]].runs[0].trials


def test_a_failing_task_is_named_after_its_retry(
    setup: tuple[Config, Protocol, Path], local_ray: RayExecutor
) -> None:
    cfg, protocol, models = setup
    tasks = [MethodTask(0, 3000, "no_replay"), MethodTask(0, 3000, "no_such_method")]
    with pytest.raises(ExecutorError, match=r"subject 3000, method no_such_method.*failed twice"):
        list(local_ray.run(Study(protocol, models), [cfg], tasks))
    with pytest.raises(ExecutorError, match=r"subject 3000 .*no_such_method.*failed twice"):
        list(LocalExecutor(workers=1).run(Study(protocol, models), [cfg], tasks))


def test_the_local_executor_retries_a_failed_job_once(
    setup: tuple[Config, Protocol, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.executors as executors

    cfg, protocol, models = setup
    real, calls = executors._work, []

    def flaky(job: Any) -> Any:
        calls.append(job[0])
        if len(calls) == 1:
            raise OSError("transient")
        return real(job)

    monkeypatch.setattr(executors, "_work", flaky)
    res = list(
        LocalExecutor(workers=1).run(
            Study(protocol, models), [cfg], [MethodTask(0, 3000, "no_replay")]
        )
    )
    assert calls == [3000, 3000] and len(res) == 1 and len(res[0].runs) == 2


def test_executor_flags_are_checked() -> None:
    with pytest.raises(ValueError, match="accepted: local, ray"):
        make_executor("dask")
    with pytest.raises(ValueError, match="--ray-address needs --executor ray"):
        make_executor("local", "127.0.0.1:6379")
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        LocalExecutor(0)


def test_cli_refuses_a_local_executor_with_an_address(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--protocol", str(TINY), "--subjects", "1", "--quiet"]
    argv += ["--executor", "local", "--ray-address", "127.0.0.1:1", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "--ray-address needs --executor ray" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listeners(pids: set[int]) -> list[str]:
    """Local addresses that processes in ``pids`` listen on (from ``ss``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=False).stdout
    found = []
    for line in out.splitlines():
        if any(f"pid={p}," in line for p in pids):
            found.append(line.split()[3])
    return found


def _ray_pids() -> set[int]:
    out = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    marks = ("ray::", "raylet", "gcs_server", "ray/dashboard", "ray/_private", "ray start")
    return {int(ln.split()[0]) for ln in out.splitlines() if any(m in ln for m in marks)}


@pytest.fixture
def ray_cluster(tmp_path: Path) -> Iterator[str]:
    """``ray start --head`` on 127.0.0.1 (2 CPUs, no dashboard), stopped by its own pid."""
    port = _free_port()
    env = dict(os.environ, **LOOPBACK_ENV, RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0")
    before = _ray_pids()
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block"]
    cmd += ["--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
    cmd += ["--include-dashboard", "false"]
    log = (tmp_path / "ray.log").open("w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "Ray runtime started" not in (tmp_path / "ray.log").read_text():
            assert proc.poll() is None, (tmp_path / "ray.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "ray start did not come up"
            time.sleep(0.5)
        started = _ray_pids() - before
        listening = _listeners(started)
        assert listening and all(
            a.rsplit(":", 1)[0] in ("127.0.0.1", "[::ffff:127.0.0.1]") for a in listening
        ), listening
        yield f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(60)
        log.close()


def test_evaluate_on_a_cluster_by_address_matches_the_local_executor(
    tmp_path: Path, local_ray: RayExecutor, ray_cluster: str
) -> None:
    import ray

    ray.shutdown()  # this process leaves the module's local Ray to join the cluster

    def evaluate(out: Path, *extra: str) -> dict[str, Any]:
        argv = ["evaluate", "--protocol", str(TINY), "--subjects", "2", "--seed", "3"]
        assert main([*argv, "--quiet", "--out", str(out), *extra]) == 0
        return json.loads((out / "results.json").read_text())

    local = evaluate(tmp_path / "local")
    remote = evaluate(tmp_path / "ray", "--ray-address", ray_cluster)
    assert not ray.is_initialized()  # the CLI disconnected; the cluster itself runs on
    for m in METHODS:
        assert remote["methods"][m]["pairs"] == local["methods"][m]["pairs"]
        assert remote["methods"][m]["torque_rmse_nm"] == local["methods"][m]["torque_rmse_nm"]
    assert remote["silhouette"] == local["silhouette"]


def test_a_grid_sweep_on_ray_writes_the_rows_of_the_local_pool(
    tmp_path: Path, local_ray: RayExecutor
) -> None:
    from app.sweep import parse_grid, run_grid

    grid = parse_grid(
        {
            "subjects": 1,
            "seeds": [0],
            "methods": ["no_replay", "manifold_replay"],
            "heel_strikes": "kinematic",
            "grid": {"adaptation.learning_rate": [5e-5, 2e-4]},
        }
    )
    cfg = load_config()
    a = run_grid(cfg, grid, tmp_path / "local", str(TINY), True, LocalExecutor(2))
    b = run_grid(cfg, grid, tmp_path / "ray", str(TINY), True, local_ray)
    assert b["computed"] == 4 and b["rows"] == a["rows"]
    assert (tmp_path / "ray" / "results.csv").read_text() == (
        tmp_path / "local" / "results.csv"
    ).read_text()


def test_no_ray_process_is_left_behind(local_ray: RayExecutor) -> None:
    """Runs last in this module: after the module's Ray stops, none of its processes live."""
    import ray

    ray.shutdown()  # what the fixture does at module end; shut down now to check
    deadline = time.monotonic() + 30
    while True:
        left = _ray_pids()
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert not left, f"Ray processes left: {sorted(left)}"
