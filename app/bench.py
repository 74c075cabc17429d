"""``hipexo bench``: how fast this machine runs hipexo, measured in one run.

Every figure is a percentile over many repetitions after a warm-up, with the spread
(min, p25, p75, max). Nothing here passes or fails: it measures and reports.

- ``inference_us``: estimator time per 100 Hz tick (one side), backend by backend: NumPy
  streaming and window (the torch-free runtime), torch over the window, ONNX Runtime
  over the window when installed; ``faster`` names the fastest by p50.
- ``update_latency_ms``: one adaptation update with a realistic buffer (>= 100 bins),
  cached features (ours) for K in {0, 1, 4, 16, 64}, and the same update recomputing
  every replayed bin's features through the frozen blocks ("naive", as the paper's
  pipeline did) at K = 4 - same run, same machine; ``update_latency_ms.<method>`` for
  every method of the replay registry (``K4`` and ``by_bins``, the same buffers);
  ``update_latency_ms.stages``: where the loop runs' updates spent their time, stage by
  stage (``controller.control.stats.UPDATE_STAGES``), idle, beside the hogs and through
  ``hipexo serve``.
- ``host``: a bare 100 Hz canary in this process, plain sleep and sleep-then-spin, with
  the spin's share of a core.
- ``loop``: a real-time trial against the simulated exoskeleton with adaptation at K = 4,
  with a canary process beside it: ``loop.canary.lateness_ms`` in the same seconds and
  ``loop.missed_unexplained`` when the trial reports its missed deadlines' times;
  ``loop.miss_causes``: cause -> count of every missed deadline (summing to them).
- ``evaluation.realtime_factor``: simulated seconds per wall second, paper protocol.
- ``memory_mb``: resident memory of the controller and adaptation processes; of a fresh
  process running both estimators for 1000 ticks without torch and with it; of a fresh
  process loaded as the controller process is, with its memory locked (``mlockall``)
  and without, and whether SciPy is in it; bytes per bin.

``bench.md`` shows the table and the histograms (PNG, beside it).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from app.executors import LocalExecutor
from controller.adaptation.adapter import Bin, SideAdapter, make_sample
from controller.adaptation.replay import METHODS
from controller.control.stats import StreamingHistogram
from controller.core.config import REPO_ROOT, Config
from controller.estimator import onnx_backend
from controller.estimator.frozen import FrozenTCN
from controller.estimator.runtime import StreamingEstimator, WindowEstimator
from controller.estimator.tcn import TCN, head_numpy, stream_features
from controller.research.evaluation import Baseline, run_protocol
from controller.research.protocol import load_protocol
from controller.runtime.canary import (
    CanaryBatch,
    run_canary,
)
from controller.sim import gait

#: Per-tick samples kept for the pictures (never written to bench.json).
Raw = dict[str, dict[str, list[float]]]


def spread(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    q = np.percentile(a, [0, 25, 50, 75, 99, 100])
    return {
        "n": int(a.size),
        "min": round(float(q[0]), 4),
        "p25": round(float(q[1]), 4),
        "p50": round(float(q[2]), 4),
        "p75": round(float(q[3]), 4),
        "p99": round(float(q[4]), 4),
        "max": round(float(q[5]), 4),
    }


class TorchWindowEstimator:
    """The torch model over the last window each tick (what the runtime used to need)."""

    def __init__(self, model: TCN) -> None:
        self.model, self.rf = model, model.rf
        self._buf = torch.zeros(1, 2, model.rf)
        self.w_head, self.b_head = head_numpy(model)
        self.samples_seen = 0

    def push(self, ipsi_deg: float, contra_deg: float) -> np.ndarray:
        self._buf[0, :, :-1] = self._buf[0, :, 1:].clone()
        self._buf[0, 0, -1], self._buf[0, 1, -1] = ipsi_deg, contra_deg
        self.samples_seen += 1
        with torch.inference_mode():
            return self.model.features(self._buf)[0, -1].double().numpy()

    def estimate(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(self.w_head @ features + self.b_head)


def inference_backends(model: TCN) -> dict[str, Callable[[], Any]]:
    """Backend name -> factory of a per-tick estimator, each from the same weights."""
    frozen: FrozenTCN = model.freeze()
    out: dict[str, Callable[[], Any]] = {
        "streaming": lambda: StreamingEstimator(frozen),
        "window": lambda: WindowEstimator(frozen),
        "torch": lambda: TorchWindowEstimator(model),
    }
    if onnx_backend.available():
        out["onnx"] = lambda: onnx_backend.OnnxWindowEstimator(frozen)
    return out


def bench_inference(
    model: TCN, ticks: int = 3000, warmup: int = 300, raw: Raw | None = None
) -> dict[str, Any]:
    rec = gait.simulate(gait.make_subject("hemiplegic", 0), [gait.Segment("LG", 0.8, 40)], 0)
    hip = rec.hip_deg
    out: dict[str, Any] = {}
    for name, make in inference_backends(model).items():
        est = make()
        times = []
        for i in range(warmup + ticks):
            t0 = time.perf_counter()
            f = est.push(hip[i, 0], hip[i, 1])
            est.estimate(f)
            dt = time.perf_counter() - t0
            if i >= warmup:
                times.append(dt * 1e6)
        out[name] = spread(times)
        if raw is not None:
            raw.setdefault("inference_us", {})[name] = times
    names = [n for n in out if isinstance(out[n], dict)]
    out["backends"] = names
    out["faster"] = min(("streaming", "window"), key=lambda n: out[n]["p50"])
    out["fastest"] = min(names, key=lambda n: out[n]["p50"])
    return out


_RSS_PROBE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    models_dir, with_torch = sys.argv[1], sys.argv[2] == "torch"
    from controller.estimator.runtime import StreamingEstimator
    if with_torch:
        from controller.estimator.tcn import TCN
        models = [TCN.load(f"{models_dir}/{s}.pt") for s in ("left", "right")]
    else:
        from controller.estimator.frozen import load_frozen_models
        models = load_frozen_models(models_dir)
    est = [StreamingEstimator(m) for m in models]
    hip = 15.0 + 20.0 * np.sin(np.arange(1000) / 16.0)
    for i in range(1000):
        for s, e in enumerate(est):
            e.estimate(e.push(hip[i], hip[i - 50 * s]))
    rss = [l for l in open("/proc/self/status") if l.startswith("VmRSS:")][0].split()[1]
    print(json.dumps({"rss_mb": int(rss) / 1024.0, "torch": "torch" in sys.modules}))
    """
)


_CONTROLLER_PROBE = textwrap.dedent(
    """
    import json, sys
    lock = sys.argv[1] == "lock"
    import controller.runtime.runtime  # what a spawned controller process imports first
    from controller.control.safety import torque_limit_nm
    from controller.control.torque import TorqueProfiles
    from controller.core.config import load_config
    from controller.runtime import controller_process as cp, realtime
    cfg = load_config()
    models = cp.load_estimators(cfg)
    TorqueProfiles.load(cfg.resolve(cfg.paths.torque_profiles_dir), torque_limit_nm(cfg))
    got = realtime.apply_scheduling("other", 0, None, lock_memory=lock)
    print(json.dumps({"rss_mb": cp.rss_mb(), "locked_mb": cp.rss_mb(field="VmLck"),
                      "scipy": "scipy" in sys.modules, "reason": got.reason}))
    """
)


def bench_controller_memory() -> dict[str, Any]:
    """VmRSS of a fresh process loaded as the controller process is (its imports, both
    estimators, the torque profiles), with ``mlockall`` and without; in the environment
    a worker starts with (controller.runtime.workers.CHILD_ENV)."""
    from controller.runtime.workers import CHILD_ENV

    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), **CHILD_ENV)
    out: dict[str, Any] = {}
    for way in ("lock", "nolock"):
        res = subprocess.run(
            [sys.executable, "-c", _CONTROLLER_PROBE, way],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        name = "controller_probe_locked" if way == "lock" else "controller_probe_unlocked"
        if res.returncode != 0:
            out[name] = None
            out[f"{name}_error"] = res.stderr.strip().splitlines()[-1:]
            continue
        probe = json.loads(res.stdout.strip().splitlines()[-1])
        out[name] = probe["rss_mb"]
        out[f"{name}_scipy_loaded"] = probe["scipy"]
        if probe.get("reason"):
            out[f"{name}_reason"] = probe["reason"]
    return out


def bench_estimator_memory(models_dir: Path) -> dict[str, Any]:
    """VmRSS of a fresh process that loads both models and runs 1000 ticks, both ways."""
    out: dict[str, Any] = {}
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    for way in ("numpy", "torch"):
        res = subprocess.run(
            [sys.executable, "-c", _RSS_PROBE, str(models_dir), way],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        if res.returncode != 0:
            out[f"estimator_{way}"] = None
            out[f"estimator_{way}_error"] = res.stderr.strip().splitlines()[-1:]
            continue
        probe = json.loads(res.stdout.strip().splitlines()[-1])
        out[f"estimator_{way}"] = round(float(probe["rss_mb"]), 1)
        out[f"estimator_{way}_imports_torch"] = bool(probe["torch"])
    return out


class _NaiveAdapter(SideAdapter):
    """The paper's pipeline: bins keep raw windows and every update pushes every bin
    (and the current data) through the frozen blocks again before ranking and training."""

    model: TCN
    raw: dict[str, np.ndarray]

    def store(self, sample_raw: np.ndarray, sample: Any) -> None:
        """Put a sample in the buffer with its raw window, untimed: filling the buffer
        through :meth:`update_naive` re-runs every stored bin through the frozen blocks
        at each of the 160 fills (O(n²), half a minute of a bench run) for nothing that
        is measured."""
        key = self._store(sample)
        if key is not None:
            self.raw[key] = sample_raw

    def update_naive(self, sample_raw: np.ndarray, sample: Any) -> float:
        t0 = time.perf_counter()
        key = self._store(sample)
        if key is not None:
            self.raw[key] = sample_raw
        stream_features(self.model, sample_raw, self.side)
        for k in self.bins:
            stream_features(self.model, self.raw[k], self.side)
        replay = self._select_replay(key)
        feats = np.concatenate([sample.features] + [b.sample.features for b in replay])
        targets = np.concatenate([sample.targets] + [b.sample.targets for b in replay])
        with np.errstate(all="ignore"):
            self._train(np.asarray(feats, dtype=np.float64), targets)
        self.n_adapt += 1
        return (time.perf_counter() - t0) * 1e3


def _samples(baseline: Baseline, n: int) -> list[tuple[np.ndarray, Any]]:
    """Two-cycle samples from varied hemiplegic walking, with their raw windows."""
    model, rf = baseline.models[0], baseline.models[0].rf
    out: list[tuple[np.ndarray, Any]] = []
    rng = np.random.default_rng(0)
    k = 0
    while len(out) < n:
        task = ("LG", "RA", "RD")[k % 3]
        v = float(rng.uniform(0.4, 1.0))
        seg = gait.Segment(task, v, 30.0, incline_deg=0.0 if task == "LG" else 5.0)
        rec = gait.simulate(gait.make_subject("hemiplegic", k % 5), [seg], k)
        feats = stream_features(model, rec.hip_deg, 0)
        hs = rec.heel_strike_indices(0)
        hs = hs[hs >= rf]
        for j in range(2, len(hs), 3):
            a, c = int(hs[j - 2]), int(hs[j])
            raw = rec.hip_deg[a - rf + 1 : c + 1]
            s = make_sample(
                feats[a : c + 1],
                rec.hip_deg[a : c + 1],
                hs[j - 2 : j + 1] - a,
                0,
                baseline.manifold,
                rec.rate_hz,
                task=f"{task} {v:.2f}",
            )
            out.append((raw, s))
        k += 1
    return out[:n]


def _open_band(cfg: Config) -> Any:
    """The adaptation config of the update benches: every stored bin eligible (the band
    opened, so K bins really are replayed even at K = 64, the worst case for latency),
    and a fine grid (each sample its own bin)."""
    return replace(
        cfg.adaptation,
        binning_after_updates=0,
        rmse_low_pct=0.0,
        rmse_high_pct=100.0,
        grid_pc=2.0,
        grid_duration_s=0.02,
    )


def bench_updates(
    cfg: Config, baseline: Baseline, reps: int = 60, keep: Raw | None = None
) -> dict[str, Any]:
    model = baseline.models[0]
    base_cfg = _open_band(cfg)
    samples = _samples(baseline, 160 + reps)
    fill, probe = samples[:160], samples[160:]
    w, b = head_numpy(model)
    out: dict[str, Any] = {"cached": {}, "naive": {}}
    bins = 0
    bin_bytes = 0.0
    for k in (0, 1, 4, 16, 64):
        ad = SideAdapter(replace(base_cfg, replay_k=k), w, b, "manifold_replay")
        for _, s in fill:
            ad.update(s)
        bins = len(ad.bins)
        times = [ad.update(s).latency_ms for _, s in probe]
        out["cached"][f"K{k}"] = spread(times)
        if keep is not None:
            keep.setdefault("update_ms", {})[f"K{k}"] = times
        if k == 4:
            bin_bytes = float(
                np.mean(
                    [
                        bn.sample.features.nbytes
                        + bn.sample.phase_pct.nbytes
                        + bn.sample.latent.nbytes
                        for bn in ad.bins.values()
                    ]
                )
            )
    naive = _NaiveAdapter(replace(base_cfg, replay_k=4), w, b, "manifold_replay")
    naive.model, naive.raw = model, {}
    for raw, s in fill:
        naive.store(raw, s)
    times = [naive.update_naive(raw, s) for raw, s in probe[:20]]  # ~0.3 s each
    out["naive"]["K4"] = spread(times)
    out["bins_in_buffer"] = bins
    out["bytes_per_bin"] = round(bin_bytes)
    out["cached_vs_naive_speedup_K4"] = round(
        out["naive"]["K4"]["p50"] / out["cached"]["K4"]["p50"], 1
    )
    return out


#: Buffer sizes the update is timed at: 10 bins to a 60-minute visit (~600).
BY_BINS = (10, 50, 100, 200, 400, 600)


def _buffer_of(samples: list[Any], n: int, rng: np.random.Generator) -> list[Any]:
    """``n`` distinct two-cycle samples from ``samples``: each reuse gets its own manifold
    position (its own bin) and a small feature perturbation (its own RMSE)."""
    out = []
    for i in range(n):
        s = samples[i % len(samples)]
        if i >= len(samples):
            noise = rng.normal(0.0, 0.05, size=s.features.shape).astype(np.float32)
            s = replace(s, features=s.features + noise, latent=s.latent + [0.0, 0.0, 10.0 * i])
        out.append(s)
    return out


def _filled(acfg: Any, w: Any, b: Any, method: str, buf: list[Any]) -> SideAdapter:
    """An adapter of ``method`` with ``buf`` stored the way the method stores (bins,
    a reservoir, statistics), as after that many updates."""
    ad = SideAdapter(acfg, w, b, method)
    ad.n_adapt = max(4, acfg.binning_after_updates)
    for s in buf:
        ad.strategy.store(ad, s)
    return ad


def bench_methods_by_bins(
    cfg: Config,
    baseline: Baseline,
    reps: int = 20,
    sizes: tuple[int, ...] = BY_BINS,
    methods: tuple[str, ...] = METHODS,
) -> dict[str, Any]:
    """Every method of the replay registry (K = 4, cached features): its compute per
    update against the buffer's size, ``by_bins``, and ``K4`` at the largest size; the
    same buffers for every method."""
    model = baseline.models[0]
    acfg = replace(_open_band(cfg), replay_k=4)
    samples = [s for _, s in _samples(baseline, 160)]
    w, b = head_numpy(model)
    out: dict[str, Any] = {}
    for method in methods:
        by: dict[str, Any] = {}
        for n in sizes:
            buf = _buffer_of(samples, n, np.random.default_rng(n))
            ad = _filled(acfg, w, b, method, buf)
            for s in samples[:3]:  # warm-up
                ad.update(replace(s, latent=s.latent + [0.0, 0.0, -1e3]))
            by[str(n)] = spread(
                [
                    ad.update(replace(s, latent=s.latent + [0.0, 0.0, -1e3 - 20.0 * j])).latency_ms
                    for j, s in enumerate(samples[:reps])
                ]
            )
        out[method] = {"K4": by[str(sizes[-1])], "by_bins": by}
    return out


def bench_updates_by_bins(
    cfg: Config, baseline: Baseline, reps: int = 40, sizes: tuple[int, ...] = BY_BINS
) -> dict[str, Any]:
    """Compute per update (K = 4, cached features) against the buffer's size, with the
    incremental ranking (ours) and with every bin ranked afresh (Algorithm 1 as written),
    same buffers; ``rescored_per_update``: the bins the incremental ranking scored."""
    model = baseline.models[0]
    acfg = replace(_open_band(cfg), replay_k=4)
    samples = [s for _, s in _samples(baseline, 160)]
    w, b = head_numpy(model)
    out: dict[str, Any] = {}
    full: dict[str, Any] = {}
    rescored: dict[str, float] = {}
    for n in sizes:
        rng = np.random.default_rng(n)
        buf = _buffer_of(samples, n, rng)
        probe = samples[:reps]
        for incremental, into in ((True, out), (False, full)):
            ad = SideAdapter(acfg, w, b, "manifold_replay")
            ad.incremental = incremental
            for s in buf:
                ad.bins[ad._key(s)] = Bin(ad._key(s), s, 0, 0)
                ad._eval.put(ad._key(s), s)
            ad.n_adapt = 4
            for s in probe[:3]:  # warm-up
                ad.update(replace(s, latent=s.latent + [0.0, 0.0, -1e3]))
            r0 = ad._eval.rescored
            times = [
                ad.update(replace(s, latent=s.latent + [0.0, 0.0, -1e3 - 20.0 * j])).latency_ms
                for j, s in enumerate(probe)
            ]
            into[str(n)] = spread(times)
            if incremental:
                rescored[str(n)] = round((ad._eval.rescored - r0) / len(probe), 1)
    return {"by_bins": out, "by_bins_full_ranking": full, "rescored_per_update": rescored}


def cpu_steal() -> tuple[int, int] | None:
    """(stolen, total) jiffies of all CPUs so far, from /proc/stat (None where unreadable).

    Steal is time a virtual CPU wanted to run and the hypervisor ran something else: no
    scheduling policy inside the machine can win it back (on this project's VM, 8-26 % of
    the CPU time during trials, with the canary late by 17-20 ms at p99 even at
    SCHED_FIFO). The bench reports its share beside every loop run, so that a missed
    deadline is told apart from a slow loop and from a slow host."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal (guest time is inside user)
    return (fields[7], sum(fields[:8])) if len(fields) >= 8 else None


def steal_pct(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of CPU time the hypervisor took between two :func:`cpu_steal` readings."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return round(100.0 * (after[0] - before[0]) / (after[1] - before[1]), 1)


def bench_loop(
    cfg: Config,
    duration_s: float,
    out_dir: Path,
    raw: Raw | None = None,
    name: str = "bench_trial",
) -> dict[str, Any]:
    """One real-time trial through the runtime (which runs the canary beside every trial
    and judges the loop's missed deadlines against it), recorded to ``name``.mcap (a
    recording is never overwritten, so each run names its own)."""
    from controller.core.spec import TrialSpec
    from controller.core.tasks import Task
    from controller.runtime.trial import HeadlessTrial, run_trial

    spec = TrialSpec(Task.LG, 1.0)
    req = HeadlessTrial(spec, duration_s, subject_seed=1, seed=1, subject_code="BENCH")
    stolen_before = cpu_steal()
    summary = run_trial(cfg, req, out_dir / f"{name}.mcap")
    host_steal = steal_pct(stolen_before, cpu_steal())
    loop = summary["loop"]
    canary = loop.get("canary")
    result = {
        "duration_s": duration_s,
        "ticks": loop["ticks"],
        "missed_deadlines": loop["missed_deadlines"],
        "missed_unexplained": loop.get("missed_unexplained"),
        "missed_explained": loop.get("missed_explained"),
        "missed_unjudged": loop.get("missed_unjudged"),
        "period_jitter_p99_ms": loop["period_jitter_p99_ms"],
        "period_jitter_max_ms": loop["period_jitter_max_ms"],
        "host_steal_pct": host_steal,
        "watchdog_trips": (summary.get("device") or {}).get("watchdog_trips"),
        "stalls": loop.get("stalls"),
        "spin_share": loop.get("spin_share"),
        "compute_ms": loop["compute_ms"],
        "scheduling": loop.get("scheduling"),
        "runaway_guard": loop.get("runaway_guard"),
        "adaptation_updates": summary["adaptation"]["updates"],
        "adaptation_latency_ms": summary["adaptation"]["latency_ms"],
        "adaptation_stages_ms": summary["adaptation"].get("stages_ms"),
        "miss_causes": loop.get("miss_causes"),
        "miss_detail": loop.get("miss_detail"),
        "slack_collections": loop.get("slack_collections"),
        "memory_mb": summary.get("memory_mb", {}),
        "start": summary.get("start", {}),
        "canary": {k: v for k, v in canary.items() if k != "lateness_hist"} if canary else None,
        "processes": summary.get("process", {}),
    }
    if raw is not None:
        if canary and isinstance(canary.get("lateness_hist"), dict):
            raw["loop_hist"] = {
                "canary lateness": _hist_points(
                    StreamingHistogram.from_dict(canary["lateness_hist"])
                )
            }
        jitter = loop.get("jitter_hist")
        if isinstance(jitter, dict):
            raw.setdefault("loop_hist", {})["loop |period - nominal|"] = _hist_points(
                StreamingHistogram.from_dict(jitter)
            )
    return result


#: A CPU hog: spins at normal priority until its parent is gone or ``limit`` seconds pass
#: (so none outlives a bench that was killed).
_HOG = textwrap.dedent(
    """
    import os, sys, time
    parent, limit = int(sys.argv[1]), float(sys.argv[2])
    end = time.monotonic() + limit
    x = 0
    while True:
        for _ in range(200_000):
            x = (x * 1103515245 + 12345) & 0xFFFFFFFF
        if os.getppid() != parent or time.monotonic() > end:
            break
    """
)


class CpuHogs:
    """``n`` busy-looping processes at normal priority, ended on exit (context manager)."""

    def __init__(self, n: int, limit_s: float) -> None:
        self.n, self.limit_s = n, limit_s
        self.procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> CpuHogs:
        for _ in range(self.n):
            self.procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _HOG, str(os.getpid()), str(self.limit_s)],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        return self

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def all_ended(self) -> bool:
        return all(p.poll() is not None for p in self.procs)


#: Fields the idle and loaded loop runs report side by side.
LOOP_FIELDS = (
    "missed_deadlines",
    "missed_unexplained",
    "period_jitter_p99_ms",
    "canary",
    "adaptation_latency_ms",
    "scheduling",
    "host_steal_pct",
    "watchdog_trips",
)


def bench_loop_loaded(
    cfg: Config, duration_s: float, out_dir: Path, hogs: int, raw: Raw | None = None
) -> dict[str, Any]:
    """The loop section again beside ``hogs`` CPU hogs of its own, ended here."""
    with CpuHogs(hogs, limit_s=duration_s + 120.0) as h:
        result = bench_loop(cfg, duration_s, out_dir, raw=raw, name="bench_trial_loaded")
        alive_during = sum(p.poll() is None for p in h.procs)
    result["load"] = {"cpu_hogs": hogs, "hogs_alive_at_end": alive_during, "pids": h.pids}
    result["load"]["hogs_ended"] = h.all_ended()
    return result


def _hist_points(h: StreamingHistogram) -> list[float]:
    """Bucket edges repeated by count (scaled to <= 20 000 points), to draw from."""
    edges, counts = h.histogram()
    scale = max(1.0, counts.sum() / 20_000)
    reps = [max(1, round(int(c) / scale)) for c in counts]  # rare stalls stay visible
    return [float(e) for e, n in zip(edges, reps, strict=True) for _ in range(n)]


class _ListOutbox:
    def __init__(self) -> None:
        self.items: list[Any] = []

    def put_nowait(self, item: Any) -> None:
        self.items.append(item)


class _Never:
    def is_set(self) -> bool:
        return False


def bench_host(
    seconds: float = 20.0, spin_s: float = 5e-4, raw: Raw | None = None
) -> dict[str, Any]:
    """A bare 100 Hz canary, doing nothing: how late this machine wakes a process, with a
    plain sleep (the first half) and with sleep-then-spin (the second), and what the
    spin costs of one core."""
    period = 0.01
    ticks = round(seconds / 2 / period)
    out: dict[str, Any] = {}
    for name, spin in (("sleep", 0.0), ("sleep_then_spin", spin_s)):
        box = _ListOutbox()
        end = run_canary(_Never(), box, period, spin, max_ticks=ticks)
        late = np.concatenate([b.lateness_s for b in box.items if isinstance(b, CanaryBatch)]) * 1e3
        late_ms = [float(v) for v in late]
        part: dict[str, Any] = {
            "wake_lateness_ms": spread(late_ms),
            "late_over_10ms": int(np.sum(late > 10)),
            "spin_margin_ms": spin * 1e3,
            "spin_share": round(end.spin_share, 4),
            "cpu_share": round(end.cpu_share, 4),
        }
        out[name] = part
        if raw is not None:
            raw.setdefault("host_ms", {})[name] = late_ms
    # Kept at the top level too: the plain-sleep figures earlier benches reported.
    out["wake_lateness_ms"] = out["sleep"]["wake_lateness_ms"]
    out["late_over_10ms"] = out["sleep"]["late_over_10ms"]
    return out


def bench_evaluation(cfg: Config, subjects: int) -> dict[str, Any]:
    protocol = load_protocol("paper", cfg.resolve(cfg.paths.protocols_dir))
    t0 = time.perf_counter()
    outs = list(
        run_protocol(
            cfg,
            protocol,
            subjects,
            0,
            ["no_replay", "manifold_replay"],
            cfg.resolve(cfg.paths.models_dir),
            LocalExecutor(),
        )
    )
    wall = time.perf_counter() - t0
    simulated = sum(o.simulated_s for o in outs) * 2
    return {
        "subjects": subjects,
        "simulated_s": simulated,
        "wall_s": round(wall, 2),
        "realtime_factor": round(simulated / wall, 1),
    }


def _measured(section: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """A section through ``hipexo serve``, or what stopped it (a start that failed on a
    loaded host): the rest of the bench is still written."""
    try:
        return section()
    except RuntimeError as exc:
        return {"error": str(exc)}


def run_bench(
    cfg: Config,
    out: Path,
    loop_s: float = 60.0,
    eval_subjects: int = 4,
    inference_ticks: int = 3000,
    update_reps: int = 60,
    host_s: float = 20.0,
    start_runs: int = 6,
    load: int = 2,
    loaded_s: float | None = None,
    serve_s: float = 0.0,
    serve_parallel: int = 200,
    storage_year: tuple[int, int, int] = (40, 20, 10),
) -> dict[str, Any]:
    """Every section; ``load`` CPU hogs for the loaded loop run (0: none), which lasts
    ``loaded_s`` (default: as the idle one); ``serve_s`` > 0 adds a trial through
    ``hipexo serve`` with ``serve_parallel`` status requests at a time; ``storage_year``:
    bins per side, visits, trials per visit of the storage section's simulated year."""
    out.mkdir(parents=True, exist_ok=True)
    models_dir = cfg.resolve(cfg.paths.models_dir)
    baseline = Baseline.load(models_dir)
    raw: Raw = {}
    result: dict[str, Any] = {"machine": {"cpus": os.cpu_count()}}
    result["inference_us"] = bench_inference(baseline.models[0], ticks=inference_ticks, raw=raw)
    result["update_latency_ms"] = bench_updates(cfg, baseline, reps=update_reps, keep=raw)
    result["update_latency_ms"].update(bench_updates_by_bins(cfg, baseline, reps=update_reps))
    result["update_latency_ms"].update(
        bench_methods_by_bins(cfg, baseline, reps=max(3, update_reps // 3))
    )
    result["host"] = bench_host(seconds=host_s, raw=raw)
    result["loop"] = bench_loop(cfg, loop_s, out, raw=raw)
    if load:
        result["loop_loaded"] = bench_loop_loaded(cfg, loaded_s or loop_s, out, load)
        result["loop_loaded"].pop("memory_mb", None)
    result["evaluation"] = bench_evaluation(cfg, eval_subjects)
    if start_runs:
        from app.bench_start import bench_start

        result["start"] = _measured(lambda: bench_start(start_runs))
    if serve_s > 0:
        from app.bench_start import bench_serve_load

        result["serve_loaded"] = _measured(lambda: bench_serve_load(serve_s, serve_parallel))
    result["memory_mb"] = result["loop"].pop("memory_mb")
    result["memory_mb"].update(bench_estimator_memory(models_dir))
    result["memory_mb"].update(bench_controller_memory())
    result["update_latency_ms"]["stages"] = {
        name: result[name].get("adaptation_stages_ms")
        for name in ("loop", "loop_loaded", "serve_loaded")
        if result.get(name, {}).get("adaptation_stages_ms")
    }
    result["memory_mb"]["bench_process"] = round(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1
    )
    result["bytes_per_bin"] = result["update_latency_ms"]["bytes_per_bin"]
    from app.bench_storage import bench_storage, storage_table

    bins, visits, trials = storage_year
    result["storage"] = bench_storage(cfg, bins=bins, visits=visits, trials=trials)
    result["figures"] = write_figures(raw, out)
    (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    md = table(result) + storage_table(result["storage"]) + figures_md(result["figures"])
    (out / "bench.md").write_text(md)
    return result


FIGURES = {
    "inference_us": ("inference.png", "Inference per tick, by backend", "µs per tick (one side)"),
    "update_ms": ("update_latency.png", "Adaptation update, cached features, by K", "ms"),
    "host_ms": ("host_wake.png", "Bare 100 Hz loop: wake-up lateness", "ms late"),
    "loop_hist": ("loop_vs_canary.png", "During the loop run", "ms"),
}


def write_figures(raw: Raw, out: Path) -> dict[str, str]:
    """One histogram per figure (log-x, one step line per series); name -> file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: dict[str, str] = {}
    for key, (fname, title, xlabel) in FIGURES.items():
        series = {n: np.asarray(v, dtype=np.float64) for n, v in raw.get(key, {}).items() if v}
        if not series:
            continue
        values = np.concatenate(list(series.values()))
        pos = values[values > 0]
        lo = float(pos.min()) if pos.size else 1e-3
        hi = max(float(values.max()), lo * 10)
        bins = np.geomspace(lo, hi, 80)
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for i, (name, v) in enumerate(series.items()):
            colour = f"C{i}"
            ax.hist(
                np.clip(v, lo, hi),
                bins=list(bins),
                histtype="step",
                lw=1.4,
                label=name,
                color=colour,
            )
            ax.axvline(float(np.percentile(v, 99)), ls=":", lw=0.8, color=colour)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("count")
        ax.set_title(f"{title} (dotted: p99)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        written[key] = fname
    return written


def figures_md(figures: dict[str, str]) -> str:
    if not figures:
        return ""
    lines = ["", "## Histograms", ""]
    for key, fname in figures.items():
        lines += [f"![{FIGURES[key][1]}]({fname})", ""]
    return "\n".join(lines)


def table(r: dict[str, Any]) -> str:
    u = r["update_latency_ms"]
    inf = r["inference_us"]
    st = inf["streaming"]
    lines = [
        "| measure | hipexo (this machine) | target | paper |",
        "| --- | --- | --- | --- |",
        f"| inference per tick, streaming (NumPy), p50 / p99 / max | {st['p50']:.0f} / "
        f"{st['p99']:.0f} / {st['max']:.0f} µs | p99 ≤ 200 µs | TensorRT on GPU |",
    ]
    label = {"window": "window (NumPy)", "torch": "window (torch)", "onnx": "window (ONNX Runtime)"}
    for name in inf.get("backends", ["streaming", "window"]):
        if name == "streaming":
            continue
        b = inf[name]
        lines.append(
            f"| inference per tick, {label.get(name, name)}, p50 / p99 / max | {b['p50']:.0f} / "
            f"{b['p99']:.0f} / {b['max']:.0f} µs | | |"
        )
    for k in ("K0", "K1", "K4", "K16", "K64"):
        c = u["cached"][k]
        target = {"K4": "p99 ≤ 10 ms", "K64": "p99 ≤ 50 ms"}.get(k, "")
        paper = "1.5 ± 0.3 s (Jetson Orin Nano)" if k == "K4" else ""
        lines.append(
            f"| update, cached, {k}, p50 / p99 | {c['p50']:.2f} / {c['p99']:.2f} ms "
            f"| {target} | {paper} |"
        )
    n = u["naive"]["K4"]
    lines.append(
        f"| update, naive (recompute features), K4, p50 / p99 | {n['p50']:.2f} / "
        f"{n['p99']:.2f} ms | cached ≥ 50x faster | |"
    )
    lines.append(f"| cached vs naive at K4 | {u['cached_vs_naive_speedup_K4']}x | ≥ 50x | |")
    lp = r["loop"]
    lines.append(
        f"| loop, {lp['duration_s']:.0f} s with adaptation: missed deadlines | "
        f"{lp['missed_deadlines']} of {lp['ticks']} | 0 | |"
    )
    lines.append(
        f"| loop period jitter p99 / max | {lp['period_jitter_p99_ms']} / "
        f"{lp['period_jitter_max_ms']} ms | p99 ≤ 1 ms | |"
    )
    can = lp.get("canary")
    if can:
        cl = can["lateness_ms"]
        lines.append(
            f"| canary beside the loop, lateness p50 / p99 / max | {cl['p50']} / {cl['p99']} / "
            f"{cl['max']} ms | | |"
        )
    lines.append(
        f"| loop misses where the canary was on time (unexplained) | "
        f"{lp.get('missed_unexplained')} | 0 | |"
    )
    lat = lp.get("adaptation_latency_ms") or {}
    lines.append(
        f"| update, trigger to first tick with the new weights (end to end), p50 / p99 | "
        f"{lat.get('p50')} / {lat.get('p99')} ms | p99 ≤ 10 ms | 1.5 ± 0.3 s |"
    )
    start = r.get("start")
    if start and "error" in start:
        lines.append(f"| trial start through the API | not measured: {start['error']} | | |")
    elif start:
        a, f, e = start["answer_ms"], start["first_tick_ms"], start["estop_answer_ms"]
        lines.append(
            f"| trial start through the API: answer / first 100 Hz tick, p50 (max) | "
            f"{a['p50']:.0f} ({a['max']:.0f}) / {f['p50']:.0f} ({f['max']:.0f}) ms "
            "| p50 ≤ 1500 ms | |"
        )
        lines.append(
            f"| E-STOP answer, trial running / idle | {e['running']['max']} / "
            f"{e['idle']['max']} ms | ≤ 100 ms | |"
        )
    h = r["host"]["wake_lateness_ms"]
    lines.append(
        f"| bare sleep loop, wake lateness p99 / max (the host) | {h['p99']:.2f} / "
        f"{h['max']:.1f} ms | | |"
    )
    sp = r["host"].get("sleep_then_spin")
    if sp:
        w = sp["wake_lateness_ms"]
        lines.append(
            f"| sleep then spin {sp['spin_margin_ms']:.1f} ms, lateness p50 / p99 / max; "
            f"spin share of a core | {w['p50']:.3f} / {w['p99']:.2f} / {w['max']:.1f} ms; "
            f"{100 * sp['spin_share']:.1f} % | | |"
        )
    ev = r["evaluation"]
    lines.append(
        f"| evaluation, paper protocol | {ev['realtime_factor']:.0f}x real time | ≥ 300x | |"
    )
    mem = r["memory_mb"]
    lines.append(
        f"| memory: controller / adaptation | {mem.get('controller')} / "
        f"{mem.get('adaptation')} MB | | |"
    )
    if mem.get("estimator_numpy") is not None:
        lines.append(
            f"| fresh process, both estimators, 1000 ticks: NumPy only / with torch | "
            f"{mem.get('estimator_numpy')} / {mem.get('estimator_torch')} MB | ≤ 120 MB | |"
        )
    if mem.get("controller_probe_locked") is not None:
        lines.append(
            f"| controller process loaded, memory locked / not locked (SciPy loaded) | "
            f"{mem.get('controller_probe_locked')} / {mem.get('controller_probe_unlocked')} MB "
            f"({mem.get('controller_probe_locked_scipy_loaded')}) | ≤ 150 MB locked | |"
        )
    lines.append(f"| bytes per stored bin | {r['bytes_per_bin']} | | |")
    lines.append(f"| bins in the benchmark buffer | {u['bins_in_buffer']} | ≥ 100 | |")
    return (
        "\n".join(lines)
        + "\n"
        + loop_table(r)
        + stages_table(u)
        + by_bins_table(u)
        + methods_table(u)
        + serve_table(r)
    )


def _causes(c: dict[str, int] | None) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted((c or {}).items())) or "–"


def stages_table(u: dict[str, Any]) -> str:
    """Each stage of an update, p50 / p99 / max (ms), in each loop run."""
    stages = {k: v for k, v in (u.get("stages") or {}).items() if v}
    if not stages:
        return ""
    runs = list(stages)
    rows = [
        "",
        "## An update's stages (ms, p50 / p99 / max)",
        "",
        "| stage | " + " | ".join(runs) + " |",
        "| --- |" + " --- |" * len(runs),
    ]

    def cell(run: str, name: str) -> str:
        v = stages[run].get(name) or {}
        return f"{v.get('p50')} / {v.get('p99')} / {v.get('max')}"

    for name in next(iter(stages.values())):
        rows.append(f"| {name} | " + " | ".join(cell(run, name) for run in runs) + " |")
    return "\n".join(rows) + "\n"


def methods_table(u: dict[str, Any]) -> str:
    """Every registry method's compute per update (K = 4) against the buffer's size."""
    methods = [m for m in METHODS if isinstance(u.get(m), dict)]
    if not methods:
        return ""
    sizes = list(u[methods[0]]["by_bins"])
    rows = [
        "",
        "## Update compute by method (K = 4, p50 / p99 ms) against the buffer's size",
        "",
        "| method | " + " | ".join(f"{n} bins" for n in sizes) + " |",
        "| --- |" + " --- |" * len(sizes),
    ]
    for m in methods:
        by = u[m]["by_bins"]
        rows.append(
            f"| {m} | "
            + " | ".join(f"{by[n]['p50']:.2f} / {by[n]['p99']:.2f}" for n in sizes)
            + " |"
        )
    return "\n".join(rows) + "\n"


def _sched(sc: dict[str, Any] | None) -> str:
    if not sc:
        return "–"
    cpu = f", cpu {sc['cpu']}" if sc.get("cpu") is not None else ""
    lock = ", locked" if sc.get("locked") else ", not locked"
    return f"{sc['policy']} {sc['priority']}{cpu}{lock}"


def loop_table(r: dict[str, Any]) -> str:
    """The loop idle and beside its own CPU hogs, side by side."""
    idle, loaded = r["loop"], r.get("loop_loaded")
    if loaded is None:
        return ""
    hogs = loaded.get("load", {}).get("cpu_hogs")
    rows = [
        "",
        f"## The loop idle and beside {hogs} CPU hogs",
        "",
        f"| measure | idle | {hogs} CPU hogs | target |",
        "| --- | --- | --- | --- |",
    ]

    def lat(lp: dict[str, Any], key: str) -> Any:
        return (lp.get("adaptation_latency_ms") or {}).get(key)

    def can(lp: dict[str, Any]) -> Any:
        return ((lp.get("canary") or {}).get("lateness_ms") or {}).get("p99")

    for name, get, target in (
        ("missed deadlines", lambda lp: f"{lp['missed_deadlines']} of {lp['ticks']}", "0"),
        ("missed, unexplained by the canary", lambda lp: lp.get("missed_unexplained"), "0"),
        ("missed deadlines' causes", lambda lp: _causes(lp.get("miss_causes")), ""),
        ("period jitter p99 (ms)", lambda lp: lp["period_jitter_p99_ms"], "≤ 0.5 loaded"),
        ("canary lateness p99 (ms)", can, ""),
        ("CPU time the hypervisor took (steal, %)", lambda lp: lp.get("host_steal_pct"), "0"),
        ("motor watchdog trips", lambda lp: lp.get("watchdog_trips"), "0"),
        (
            "update end to end p50 / p99 (ms)",
            lambda lp: f"{lat(lp, 'p50')} / {lat(lp, 'p99')}",
            "p99 ≤ 10",
        ),
        ("scheduling", lambda lp: _sched(lp.get("scheduling")), "fifo"),
        ("canary scheduling", lambda lp: _sched((lp.get("canary") or {}).get("scheduling")), ""),
        (
            "loop's share of its core",
            lambda lp: (lp.get("runaway_guard") or {}).get("cpu_share"),
            "",
        ),
    ):
        rows.append(f"| {name} | {get(idle)} | {get(loaded)} | {target} |")
    return "\n".join(rows) + "\n"


def by_bins_table(u: dict[str, Any]) -> str:
    by, full = u.get("by_bins"), u.get("by_bins_full_ranking", {})
    if not by:
        return ""
    rows = [
        "",
        "## Update compute (K = 4) against the buffer's size",
        "",
        "| bins | incremental p50 / p99 (ms) | bins re-scored per update "
        "| full ranking p50 / p99 (ms) |",
        "| --- | --- | --- | --- |",
    ]
    for n, v in by.items():
        f = full.get(n, {})
        rows.append(
            f"| {n} | {v['p50']:.2f} / {v['p99']:.2f} | {u['rescored_per_update'].get(n)} "
            f"| {f.get('p50', float('nan')):.2f} / {f.get('p99', float('nan')):.2f} |"
        )
    return "\n".join(rows) + "\n"


def serve_table(r: dict[str, Any]) -> str:
    sv = r.get("serve_loaded")
    if not sv:
        return ""
    if "error" in sv:
        head = "\n## A trial through hipexo serve under status requests\n\n"
        return f"{head}not measured: {sv['error']}\n"
    return (
        "\n## A trial through hipexo serve under status requests\n\n"
        "| measure | value | target |\n| --- | --- | --- |\n"
        f"| trial length, parallel GET /api/status | {sv['duration_s']} s, {sv['parallel']} | |\n"
        f"| status requests answered (non-2xx) | {sv['requests']} ({sv['errors']}) | |\n"
        f"| missed deadlines | {sv['missed_deadlines']} of {sv['ticks']} | 0 |\n"
        f"| missed deadlines' causes | {_causes(sv.get('miss_causes'))} | |\n"
        f"| update end to end p50 / p99 / max | "
        f"{(sv.get('adaptation_latency_ms') or {}).get('p50')} / "
        f"{(sv.get('adaptation_latency_ms') or {}).get('p99')} / "
        f"{(sv.get('adaptation_latency_ms') or {}).get('max')} ms | max ≤ 50 ms |\n"
        f"| motor watchdog trips | {sv['watchdog_trips']} | 0 |\n"
        f"| scheduling | {_sched(sv.get('scheduling'))} | fifo |\n"
    )
