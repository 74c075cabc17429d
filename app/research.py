"""Researcher commands: ``hipexo evaluate`` (protocol or recording) and ``hipexo sweep``."""

from __future__ import annotations

import csv
import json
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app import report
from controller.adaptation.adapter import SideAdapter
from controller.core.config import Config
from controller.core.tables import HeelStrikeSource
from controller.estimator.tcn import head_numpy, phase_rmse_pct, stream_features
from controller.research.evaluation import (
    EVAL_METHODS,
    REFERENCES,
    Baseline,
    Executor,
    MethodResult,
    MethodTask,
    Study,
    SubjectOutcome,
    assemble_outcome,
    improvement,
    pool_timing,
    run_protocol,
    stream_side,
    subject_seeds,
    summarise,
    summarise_event_figures,
)
from controller.research.protocol import Protocol, load_protocol
from controller.sim import gait


class ResearchError(Exception):
    """A user-facing error (bad flag value or input file)."""


def parse_methods(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in EVAL_METHODS]
    if bad or not names:
        raise ResearchError(
            f"unknown method(s) {', '.join(bad) or '(none given)'}; "
            f"accepted: {', '.join(EVAL_METHODS)}"
        )
    return list(dict.fromkeys(names))


def _progress(total: int, quiet: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", disable=quiet, file=sys.stderr)


def _default_executor(executor: Executor | None) -> Executor:
    from app.executors import LocalExecutor

    return executor if executor is not None else LocalExecutor()


def _collect(
    cfg: Config,
    protocol: Protocol,
    subjects: int,
    seed: int,
    methods: list[str],
    models_dir: Path,
    quiet: bool,
    desc: str,
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value,
    executor: Executor | None = None,
) -> list[SubjectOutcome]:
    """Every subject's outcome; the bar counts (subject, method) runs across the cluster."""
    outcomes: list[SubjectOutcome] = []
    with _progress(subjects * len(methods), quiet, desc) as bar:
        runs = run_protocol(
            cfg,
            protocol,
            subjects,
            seed,
            methods,
            models_dir,
            _default_executor(executor),
            heel_strikes=heel_strikes,
            on_task=lambda _res: bar.update(1),
        )
        outcomes.extend(runs)
    return sorted(outcomes, key=lambda o: o.subject)


def run_cells(
    study: Study,
    configs: list[Config],
    tasks: list[MethodTask],
    executor: Executor | None,
    quiet: bool,
    desc: str,
) -> Iterator[MethodResult]:
    """Every task through ``executor`` (local pool by default), with one progress bar."""
    with _progress(len(tasks), quiet, desc) as bar:
        for res in _default_executor(executor).run(study, configs, tasks):
            bar.update(1)
            yield res


def evaluate_protocol(
    cfg: Config,
    protocol_name: str,
    subjects: int,
    seed: int,
    methods: list[str],
    out: Path,
    quiet: bool,
    command: str,
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value,
    executor: Executor | None = None,
) -> dict[str, Any]:
    protocol = load_protocol(protocol_name, cfg.resolve(cfg.paths.protocols_dir))
    models_dir = cfg.resolve(cfg.paths.models_dir)
    Baseline.load(models_dir)  # fail early, before spawning workers
    t0 = time.perf_counter()
    outcomes = _collect(
        cfg,
        protocol,
        subjects,
        seed,
        methods,
        models_dir,
        quiet,
        "evaluate",
        heel_strikes,
        executor,
    )
    wall = time.perf_counter() - t0
    simulated = sum(o.simulated_s for o in outcomes) * len(methods)
    summary = summarise(outcomes, methods, protocol)
    sil = report.silhouettes(outcomes)
    results: dict[str, Any] = {
        "protocol": protocol.name,
        "population": protocol.population,
        "subjects": subjects,
        "subject_seeds": [o.subject for o in outcomes],
        "seed": seed,
        "heel_strikes": heel_strikes,
        "contralateral_fusion": heel_strikes == HeelStrikeSource.KINEMATIC
        and cfg.heel_strikes.contralateral_fusion,
        "heel_strike_timing": pool_timing([e for o in outcomes for e in o.heel_strike_timing]),
        "wall_s": round(wall, 2),
        "simulated_s": round(simulated, 1),
        "realtime_factor": round(simulated / wall, 1),
        "zeroing": protocol.zeroing.__dict__,
        "methods": summary,
        "events": summarise_event_figures(outcomes, methods),
        "improvement_pct": improvement(summary),
        "comparisons": report.comparisons(summary),
        "statistics": report.statistics(summary),
        "retention": {
            "improvement_pct": improvement(summary, retention=True),
            "comparisons": report.comparisons(summary, retention=True),
            "statistics": report.statistics(summary, retention=True),
        },
        "silhouette": {
            "per_subject": sil,
            "mean": float(np.mean(list(sil.values()))),
            "sd": float(np.std(list(sil.values()))),
        },
        "replay_distribution": report.replay_distribution(outcomes),
        "paper": report.PAPER,
        "config": {"adaptation": cfg.adaptation.__dict__},
    }
    out.mkdir(parents=True, exist_ok=True)
    results["figures"] = report.figures(results, outcomes, out)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    (out / "report.md").write_text(report.markdown(results, command))
    return results


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_recording_csv(path: Path) -> gait.GaitRecording:
    """Read a recording in the ``hipexo simulate`` CSV format (header checked)."""
    if not path.exists():
        raise ResearchError(f"recording not found: {path}")
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or tuple(rows[0]) != gait.CSV_HEADER:
        raise ResearchError(
            f"{path}: the header must be {','.join(gait.CSV_HEADER)} (the 'hipexo simulate' format)"
        )
    try:
        data = np.array(rows[1:], dtype=np.float64)
    except ValueError as exc:
        raise ResearchError(f"{path}: non-numeric value ({exc})") from None
    if data.ndim != 2 or data.shape[0] < 300 or data.shape[1] != 7:
        raise ResearchError(f"{path}: expected 7 columns and at least 3 s of samples")
    dt = np.diff(data[:, 0])
    if not np.allclose(dt, 0.01, atol=1e-3):
        raise ResearchError(f"{path}: samples must be at 100 Hz (time_s steps of 0.01 s)")
    if not np.all(np.isfinite(data[:, 1:3])):
        raise ResearchError(f"{path}: hip angles contain NaN or infinite values")
    n = len(data)
    return gait.GaitRecording(
        time_s=data[:, 0],
        hip_deg=data[:, 1:3],
        phase_pct=data[:, 3:5],
        heel_strike=data[:, 5:7] > 0.5,
        speed_mps=np.full(n, np.nan),
        incline_deg=np.zeros(n),
        task=np.full(n, "", dtype="<U2"),
        subject=gait.make_subject("able-bodied", 0),
        meta={"source": str(path)},
    )


def evaluate_recording(
    cfg: Config, path: Path, methods: list[str], out: Path, window_s: float = 10.0
) -> dict[str, Any]:
    """Adapt over a recorded CSV with its own heel strikes; phase RMSE over time."""
    labelled = [m for m in ("task_label_replay", "oracle_replay") if m in methods]
    if labelled:
        raise ResearchError(f"{', '.join(labelled)} needs task labels, which a CSV recording lacks")
    offline = [m for m in methods if m in REFERENCES]
    if offline:
        raise ResearchError(
            f"{', '.join(offline)} is fitted over a whole protocol; use --protocol, not --data"
        )
    rec = read_recording_csv(path)
    baseline = Baseline.load(cfg.resolve(cfg.paths.models_dir))
    win = round(window_s * rec.rate_hz)
    results: dict[str, Any] = {
        "data": str(path),
        "duration_s": len(rec) / rec.rate_hz,
        "window_s": window_s,
        "methods": {},
    }
    for method in methods:
        per_side = []
        updates = 0
        for s in range(2):
            model = baseline.models[s]
            feats = stream_features(model, rec.hip_deg, s)
            w, b = head_numpy(model)
            ad = SideAdapter(replace(cfg.adaptation), w, b, method, s)
            est = stream_side(ad, feats, rec, s, baseline.manifold, 0, cfg, "", model.rf)
            updates += ad.n_adapt
            truth = rec.phase_pct[:, s]
            per_side.append(
                [
                    phase_rmse_pct(est[i : i + win], truth[i : i + win])
                    for i in range(0, len(rec), win)
                ]
            )
        curve = np.nanmean(np.array(per_side), axis=0)
        results["methods"][method] = {
            "phase_rmse_pct_over_time": [round(float(v), 3) for v in curve],
            "first_window_phase_rmse_pct": round(float(curve[0]), 3),
            "last_window_phase_rmse_pct": round(float(curve[-1]), 3),
            "updates": updates,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


#: The learning-rate study: the paper adapts at 5e-5, 50x its offline rate of 1e-6.
SWEEP_LEARNING_RATES = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3)
SWEEP_STUDIES = ("frequency", "K", "lr")


def sweep(
    cfg: Config,
    protocol_name: str,
    subjects: int,
    seed: int,
    out: Path,
    quiet: bool,
    executor: Executor | None = None,
    methods: list[str] | None = None,
    heel_strikes: str = HeelStrikeSource.FORCE_PLATE.value,
    studies: tuple[str, ...] = SWEEP_STUDIES,
) -> dict[str, Any]:
    """The paper's parameter study (its Fig. 5): update frequency and replay number K,
    and a learning-rate study (1e-5 ... 1e-3).

    All settings run as one set of tasks, so each subject is prepared once. Every setting
    runs each of ``methods`` (default manifold replay alone); a row's top-level figures
    are manifold replay's when it ran, the first method's otherwise, and ``methods``
    holds every method's.
    """
    methods = methods or ["manifold_replay"]
    bad = [s for s in studies if s not in SWEEP_STUDIES]
    if bad:
        raise ResearchError(f"unknown sweep study {bad}; accepted: {', '.join(SWEEP_STUDIES)}")
    protocol = load_protocol(protocol_name, cfg.resolve(cfg.paths.protocols_dir))
    models_dir = cfg.resolve(cfg.paths.models_dir)
    Baseline.load(models_dir)
    settings = _sweep_settings(cfg, studies)
    main_method = "manifold_replay" if "manifold_replay" in methods else methods[0]
    study = Study(
        protocol,
        models_dir,
        heel_strikes=heel_strikes,
        contra_fusion=cfg.heel_strikes.contralateral_fusion,
        assist=cfg.assist,
    )
    configs = [c for _name, c in settings]
    by_cell = _sweep_outcomes(
        study, configs, subject_seeds(subjects, seed), methods, executor, quiet
    )
    rows = [
        _sweep_row(name, c, summarise(by_cell[i], methods, protocol), main_method)
        for i, (name, c) in enumerate(settings)
    ]
    result = {
        "protocol": protocol.name,
        "subjects": subjects,
        "seed": seed,
        "method": main_method,
        "methods": methods,
        "heel_strikes": heel_strikes,
        "settings": rows,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(result, indent=2) + "\n")
    _fig_sweep(rows, out)
    return result


def _sweep_settings(cfg: Config, studies: tuple[str, ...]) -> list[tuple[str, Config]]:
    """Each setting of the chosen studies: its name and ``cfg`` with that setting."""
    settings: list[tuple[str, Config]] = []
    if "frequency" in studies:
        for cycles in (1, 2, 3, 4):
            # The paper triggers every third heel strike for two cycles: one cycle is
            # skipped after each pair. We keep that rule for every frequency.
            ad = replace(
                cfg.adaptation, cycles_per_update=cycles, trigger_every_heel_strikes=cycles + 1
            )
            settings.append((f"cycles={cycles}", replace(cfg, adaptation=ad)))
    if "K" in studies:
        for k in (0, 1, 2, 4, 8, 16):
            ad = replace(cfg.adaptation, replay_k=k)
            settings.append((f"K={k}", replace(cfg, adaptation=ad)))
    if "lr" in studies:
        for lr in SWEEP_LEARNING_RATES:
            ad = replace(cfg.adaptation, learning_rate=lr)
            settings.append((f"lr={lr:g}", replace(cfg, adaptation=ad)))
    return settings


def _sweep_outcomes(
    study: Study,
    configs: list[Config],
    seeds: list[int],
    methods: list[str],
    executor: Executor | None,
    quiet: bool,
) -> dict[int, list[SubjectOutcome]]:
    """Every subject's outcome per setting (by its index in ``configs``), assembled as
    soon as all of ``methods`` have run for that subject and setting."""
    tasks = [MethodTask(i, s, m) for i in range(len(configs)) for s in seeds for m in methods]
    pending: dict[tuple[int, int], dict[str, MethodResult]] = defaultdict(dict)
    by_cell: dict[int, list[SubjectOutcome]] = {i: [] for i in range(len(configs))}
    for res in run_cells(study, configs, tasks, executor, quiet, "sweep"):
        got = pending[(res.task.cell, res.task.subject)]
        got[res.task.method] = res
        if len(got) == len(methods):
            first = next(iter(got.values()))
            by_cell[res.task.cell].append(
                assemble_outcome(
                    res.task.subject,
                    first.latents,
                    first.simulated_s,
                    {m: r.runs for m, r in got.items()},
                    methods,
                    first.heel_strike_timing,
                )
            )
    return by_cell


def _sweep_row(name: str, c: Config, summary: dict[str, Any], main_method: str) -> dict[str, Any]:
    """One setting's row of sweep.json: ``main_method``'s figures, then every method's."""
    m = summary[main_method]
    return {
        "setting": name,
        "cycles_per_update": c.adaptation.cycles_per_update,
        "trigger_every_heel_strikes": c.adaptation.trigger_every_heel_strikes,
        "replay_k": c.adaptation.replay_k,
        "learning_rate": c.adaptation.learning_rate,
        "testing_phase_rmse_pct": m["phase_rmse_pct"],
        "testing_torque_rmse_nm": m["torque_rmse_nm"],
        "personalization_phase_rmse_pct": round(
            float(np.mean(m["personalization_phase_rmse_pct"])), 4
        ),
        "first_task_phase_rmse_pct": m["personalization_phase_rmse_pct"][0],
        "update_latency_ms": m["update_latency_ms"],
        "updates": m["updates"],
        "methods": {
            k: {
                "testing_torque_rmse_nm": v["torque_rmse_nm"],
                "testing_phase_rmse_pct": v["phase_rmse_pct"],
                "personalization_phase_rmse_pct": round(
                    float(np.mean(v["personalization_phase_rmse_pct"])), 4
                ),
            }
            for k, v in summary.items()
        },
        "comparisons": report.comparisons(summary),
    }


def _fig_sweep(rows: list[dict[str, Any]], out: Path) -> None:
    import matplotlib.pyplot as plt

    fig, (a, b, lr_ax) = plt.subplots(1, 3, figsize=(15, 3.5))
    freq = [r for r in rows if r["setting"].startswith("cycles")]
    a.plot(
        [r["cycles_per_update"] for r in freq],
        [r["personalization_phase_rmse_pct"] for r in freq],
        "o-",
        label="personalization",
    )
    a.plot(
        [r["cycles_per_update"] for r in freq],
        [r["testing_phase_rmse_pct"] for r in freq],
        "s-",
        label="testing",
    )
    a.set_xlabel("gait cycles per update")
    a.set_ylabel("phase RMSE (%)")
    a.set_title("Update frequency")
    a.legend()
    ks = [r for r in rows if r["setting"].startswith("K=")]
    b.plot([r["replay_k"] for r in ks], [r["testing_phase_rmse_pct"] for r in ks], "o-", c="C0")
    b.set_xlabel("maximum replay number K")
    b.set_ylabel("testing phase RMSE (%)", color="C0")
    b.set_xscale("symlog", linthresh=1)
    b2 = b.twinx()
    b2.plot([r["replay_k"] for r in ks], [r["update_latency_ms"]["p50"] for r in ks], "s--", c="C3")
    b2.set_ylabel("update latency p50 (ms)", color="C3")
    b.set_title("Replay number")
    lrs = [r for r in rows if r["setting"].startswith("lr=")]
    for name in lrs[0]["methods"] if lrs else []:
        lr_ax.plot(
            [r["learning_rate"] for r in lrs],
            [r["methods"][name]["testing_torque_rmse_nm"] for r in lrs],
            "o-",
            label=name,
            color=report.METHOD_COLOURS.get(name),
        )
    lr_ax.set_xscale("log")
    lr_ax.set_xlabel("learning rate")
    lr_ax.set_ylabel("testing torque RMSE (N·m)")
    lr_ax.set_title("Learning rate (paper 5e-5)")
    if lrs:
        lr_ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=120)
    plt.close(fig)
