"""The processes that run a trial load no SciPy, and start with BLAS at one thread."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from controller.core.config import REPO_ROOT
from controller.runtime.workers import CHILD_ENV

_PROBE = textwrap.dedent(
    """
    import json, os, sys
    import controller.runtime.runtime  # what a spawned worker imports first
    from controller.control.loop import ControlLoop
    from controller.control.gait_events import KinematicHeelStrikeDetector, refine_heel_strikes
    from controller.control.safety import torque_limit_nm
    from controller.control.torque import TorqueProfiles
    from controller.core.config import load_config
    from controller.runtime import controller_process as cp
    from controller.runtime.adaptation_process import AdaptationService
    import numpy as np
    cfg = load_config()
    cp.load_estimators(cfg)
    p = TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), torque_limit_nm(cfg))
    p.torque_nm("LG", 1.0, np.array([10.0, 60.0]))
    hip = 20.0 * np.sin(np.arange(400) / 16.0)
    refine_heel_strikes(hip, np.array([100, 200, 300]), 100.0, 0.05, contra_deg=-hip,
                        contra_offset_fraction=0.1, agree_fraction=0.25)
    AdaptationService(cfg)
    print(json.dumps({"scipy": sorted(m for m in sys.modules if m.split(".")[0] == "scipy"),
                      "sim": sorted(m for m in sys.modules if m.startswith("controller.sim")),
                      "blas": os.environ.get("OPENBLAS_NUM_THREADS")}))
    """
)


def test_trial_processes_import_no_scipy() -> None:
    env = {k: v for k, v in os.environ.items() if k not in CHILD_ENV}
    env = dict(env, PYTHONPATH=str(REPO_ROOT), **CHILD_ENV)
    res = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["scipy"] == []
    assert got["sim"] == []
    assert got["blas"] == "1"


def test_workers_start_with_one_blas_thread() -> None:
    import multiprocessing

    from controller.runtime.workers import WorkerProcess

    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    saved = {k: os.environ.pop(k) for k in list(CHILD_ENV) if k in os.environ}
    try:
        proc = WorkerProcess(ctx, _report_env, (q,), "env-probe").start()
        got = q.get(timeout=120)
        proc.join(30)
        assert all(k not in os.environ for k in CHILD_ENV)  # the parent's is as it was
    finally:
        os.environ.update(saved)
    assert got == CHILD_ENV


def _report_env(q: object) -> None:
    q.put({k: os.environ.get(k) for k in CHILD_ENV})  # type: ignore[attr-defined]
