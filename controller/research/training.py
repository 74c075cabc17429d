"""Baseline training: the able-bodied TCN models (left, right) and the gait-manifold PCA.

``hipexo train-baseline`` calls :func:`train_baseline`. The population is shaped like
the paper's ("Gait Phase Estimation"): 11 able-bodied people, ~15 h, level ground at
0.2-1.4 m/s in 0.2 m/s steps, ramps of +-5 and +-10 deg at 0.4-1.0 m/s, plus speed and
incline transitions. Three further able-bodied subjects are held out for validation
and model selection. The unadapted baseline is then measured on the emulated
hemiplegic population, on the six tasks of the paper's protocol.

Optimiser: Adam at 2e-3 with cosine decay and batch 32 windows of 5 s. The paper used
1e-6 with batch 16, for a GPU run of unstated length; training here has to finish
on a 2-core CPU in minutes (the issue allows 15), so the rate is larger and the
schedule short. Same seed and thread count, same weights and metrics.

Each model is also exported (:func:`export_frozen_models`) to ``left.npz`` /
``right.npz``, which the controller and adaptation processes load without torch
(:mod:`controller.estimator.frozen`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from sklearn.metrics import silhouette_score

from controller.adaptation.manifold import GaitManifold, cycles_of
from controller.core.config import Config
from controller.estimator.frozen import file_sha256
from controller.estimator.tcn import (
    TCN,
    cos_sin_from_phase,
    phase_from_cos_sin,
    phase_rmse_pct,
    side_inputs,
    write_json,
)
from controller.sim import gait

FloatArray = NDArray[np.float64]
SIDES = ("left", "right")

#: Subject-seed namespaces: training, validation and the hemiplegic evaluation never
#: share a person.
TRAIN_SEED_BASE = 0
VAL_SEED_BASE = 1000
HEMI_SEED_BASE = 0


def able_bodied_conditions(duration_s: float) -> list[tuple[str, list[gait.Segment]]]:
    """The paper's training task set: steady conditions and transitions."""
    conds: list[tuple[str, list[gait.Segment]]] = []
    for v in (0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4):
        conds.append((f"LG {v:.1f}", [gait.Segment("LG", v, duration_s)]))
    for task in ("RA", "RD"):
        for inc in (5.0, 10.0):
            for v in (0.4, 0.6, 0.8, 1.0):
                conds.append(
                    (
                        f"{task}{inc:.0f} {v:.1f}",
                        [gait.Segment(task, v, duration_s, incline_deg=inc)],
                    )
                )
    third = duration_s / 3.0
    conds += [
        ("transition LG speed up", [gait.Segment("LG", 0.4, duration_s, end_speed_mps=1.4)]),
        ("transition LG speed down", [gait.Segment("LG", 1.4, duration_s, end_speed_mps=0.2)]),
        (
            "transition RA speed",
            [gait.Segment("RA", 0.4, duration_s, incline_deg=5.0, end_speed_mps=1.0)],
        ),
        (
            "transition RD incline",
            [gait.Segment("RD", 0.8, duration_s, incline_deg=5.0, end_incline_deg=10.0)],
        ),
        (
            "transition LG-RA-RD",
            [
                gait.Segment("LG", 0.8, third),
                gait.Segment("RA", 0.8, third, incline_deg=5.0),
                gait.Segment("RD", 0.8, third, incline_deg=5.0),
            ],
        ),
    ]
    return conds


def hemiplegic_tasks(duration_s: float) -> list[tuple[str, gait.Segment]]:
    """The six personalization tasks of the paper's protocol (ramps at 5 deg)."""
    tasks = []
    for task in ("LG", "RA", "RD"):
        for name, v in (("slow", gait.HEMI_SLOW_MPS), ("nominal", gait.HEMI_NOMINAL_MPS)):
            inc = 0.0 if task == "LG" else 5.0
            tasks.append((f"{task} {name}", gait.Segment(task, v, duration_s, incline_deg=inc)))
    return tasks


@dataclass(frozen=True)
class TrainingPlan:
    train_subjects: int = 11
    val_subjects: int = 3
    condition_s: float = 180.0
    val_condition_s: float = 30.0
    hemi_subjects: int = 9
    hemi_task_s: float = 60.0
    epochs: int = 4
    batch_size: int = 32
    chunk_len: int = 500
    learning_rate: float = 2e-3
    threads: int = 2
    silhouette_sample: int = 6000
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def paper(cls) -> TrainingPlan:
        return cls()

    @classmethod
    def quick(cls) -> TrainingPlan:
        """A few minutes of data: exercises the whole path in seconds (tests, smoke)."""
        return cls(
            train_subjects=2,
            val_subjects=1,
            condition_s=12.0,
            val_condition_s=8.0,
            hemi_subjects=1,
            hemi_task_s=10.0,
            epochs=1,
            silhouette_sample=500,
        )


def export_frozen_models(models_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Export ``models_dir/{left,right}.pt`` to ``{left,right}.npz`` (in ``out_dir``, by
    default beside them) for the torch-free runtime; returns the written paths.

    Each ``.npz`` records the SHA-256 of its ``.pt``, so a stale export is detectable.
    """
    models_dir = Path(models_dir)
    out_dir = models_dir if out_dir is None else Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for side in SIDES:
        src = models_dir / f"{side}.pt"
        if not src.is_file():
            raise FileNotFoundError(
                f"{src}: no trained model to export (expected left.pt, right.pt)"
            )
        meta = {"side": side, "source": src.name, "source_sha256": file_sha256(src)}
        written.append(TCN.load(src).freeze(meta).save(out_dir / f"{side}.npz"))
    return written


def _simulate_population(
    population: str, seeds: Iterable[int], conditions: list[tuple[str, list[gait.Segment]]]
) -> list[tuple[str, gait.GaitRecording]]:
    out = []
    for s in seeds:
        subject = gait.make_subject(population, s)
        for k, (label, segments) in enumerate(conditions):
            out.append((label, gait.simulate(subject, segments, seed=1000 * s + k)))
    return out


def _chunks(
    recordings: list[gait.GaitRecording], side: int, chunk_len: int, rf: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows of chunk_len samples whose valid outputs tile each recording."""
    step = chunk_len - rf + 1
    xs, ys = [], []
    for rec in recordings:
        x = side_inputs(rec.hip_deg, side)
        y = cos_sin_from_phase(rec.phase_pct[:, side])
        for start in range(0, len(rec) - chunk_len + 1, step):
            xs.append(x[start : start + chunk_len].T)
            ys.append(y[start + rf - 1 : start + chunk_len])
    return (
        torch.as_tensor(np.stack(xs), dtype=torch.float32),
        torch.as_tensor(np.stack(ys), dtype=torch.float32),
    )


@torch.no_grad()
def predict_phase(model: TCN, rec: gait.GaitRecording, side: int) -> FloatArray:
    """Phase estimate (%) at every sample; NaN until the 1 s window is full."""
    x = torch.as_tensor(side_inputs(rec.hip_deg, side).T[None], dtype=torch.float32)
    out = np.full(len(rec), np.nan)
    out[model.rf - 1 :] = phase_from_cos_sin(model(x)[0].double().numpy())
    return out


def recording_rmse(model: TCN, rec: gait.GaitRecording, side: int) -> float:
    return phase_rmse_pct(predict_phase(model, rec, side), rec.phase_pct[:, side])


def _train_side(
    cfg: Config,
    plan: TrainingPlan,
    train: list[gait.GaitRecording],
    val: list[gait.GaitRecording],
    side: int,
    seed: int,
    progress: Callable[[str], None],
) -> tuple[TCN, float]:
    torch.manual_seed(seed * 2 + side)
    model = TCN(cfg.estimator)
    x, y = _chunks(train, side, plan.chunk_len, model.rf)
    steps_per_epoch = math.ceil(len(x) / plan.batch_size)
    total = steps_per_epoch * plan.epochs
    opt = torch.optim.Adam(model.parameters(), lr=plan.learning_rate)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.5 * (1.0 + math.cos(math.pi * min(i, total) / total))
    )
    gen = torch.Generator().manual_seed(seed * 7919 + side)
    best_rmse, best_state = math.inf, None
    for epoch in range(plan.epochs):
        model.train()
        order = torch.randperm(len(x), generator=gen)
        for i in range(steps_per_epoch):
            idx = order[i * plan.batch_size : (i + 1) * plan.batch_size]
            loss = torch.mean((model(x[idx]) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            sched.step()
        model.eval()
        rmse = float(np.mean([recording_rmse(model, r, side) for r in val]))
        progress(f"{SIDES[side]} epoch {epoch + 1}/{plan.epochs}: val phase RMSE {rmse:.2f} %")
        if rmse < best_rmse:
            best_rmse = rmse
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
    assert best_state is not None
    model.load_state_dict(best_state)
    model.eval()
    return model, best_rmse


def _silhouettes(
    manifold: GaitManifold, labelled: list[tuple[str, gait.GaitRecording]], sample: int, seed: int
) -> dict[str, float]:
    """Silhouette of task clusters in the 3-d latent space (axes z-scored).

    The paper reports 0.15 "across task clusters" on its able-bodied data without
    defining the clusters. We report three readings: clusters = steady conditions
    (task x incline x speed) pooled over subjects (the headline number), clusters =
    task mode (LG/RA/RD), and the per-subject silhouette of the conditions, averaged.
    Transitions have no single label and are left out. Axes are z-scored so that
    degrees and seconds weigh alike.
    """
    latents, labels, subjects = [], [], []
    for label, rec in labelled:
        if label.startswith("transition"):
            continue
        for side in range(2):
            vec, dur = cycles_of(rec.hip_deg, rec.heel_strike_indices(side), side, rec.rate_hz)
            if len(vec):
                latents.append(manifold.latent(vec, dur))
                labels += [label] * len(vec)
                subjects += [rec.subject.seed] * len(vec)
    z = np.concatenate(latents)
    lab, subj = np.asarray(labels), np.asarray(subjects)

    def score(points: FloatArray, groups: NDArray[np.str_]) -> float:
        points = (points - points.mean(axis=0)) / points.std(axis=0)
        n = min(sample, len(points))
        return float(silhouette_score(points, groups, sample_size=n, random_state=seed))

    modes = np.asarray([x[:2] for x in lab])
    per_subject = [score(z[subj == s], lab[subj == s]) for s in np.unique(subj)]
    return {
        "conditions": score(z, lab),
        "task_mode": score(z, modes),
        "within_subject": float(np.mean(per_subject)),
    }


def train_baseline(
    cfg: Config,
    plan: TrainingPlan,
    seed: int,
    out_dir: Path,
    progress: bool = True,
) -> dict[str, Any]:
    """Train, validate, fit the PCA, measure the baseline; write everything to out_dir."""
    t0 = time.perf_counter()
    torch.set_num_threads(plan.threads)
    say: Callable[[str], None] = print if progress else (lambda _msg: None)
    conds = able_bodied_conditions(plan.condition_s)
    train_seeds = range(
        TRAIN_SEED_BASE + seed * 100, TRAIN_SEED_BASE + seed * 100 + plan.train_subjects
    )
    val_seeds = range(VAL_SEED_BASE + seed * 100, VAL_SEED_BASE + seed * 100 + plan.val_subjects)
    train = _simulate_population("able-bodied", train_seeds, conds)
    val = _simulate_population(
        "able-bodied", val_seeds, able_bodied_conditions(plan.val_condition_s)
    )
    hours = sum(len(r) for _, r in train) / gait.RATE_HZ / 3600.0
    say(f"simulated {len(train_seeds)} able-bodied subjects, {hours:.1f} h of walking")

    train_recs = [r for _, r in train]
    val_recs = [r for _, r in val]
    models: list[TCN] = []
    val_rmse: list[float] = []
    for side in range(2):
        model, rmse = _train_side(cfg, plan, train_recs, val_recs, side, seed, say)
        models.append(model)
        val_rmse.append(rmse)

    # Gait manifold: PCA of both sides' cycles of the training population.
    vecs = []
    n_cycles = 0
    for rec in train_recs:
        for side in range(2):
            v, _ = cycles_of(rec.hip_deg, rec.heel_strike_indices(side), side, rec.rate_hz)
            vecs.append(v)
            n_cycles += len(v)
    manifold = GaitManifold.fit(np.concatenate(vecs))
    silhouette = _silhouettes(manifold, train, plan.silhouette_sample, seed)

    # The unadapted baseline on emulated hemiplegic gait, per task and side.
    hemi: dict[str, list[float]] = {}
    for s in range(HEMI_SEED_BASE, HEMI_SEED_BASE + plan.hemi_subjects):
        subject = gait.make_subject("hemiplegic", s)
        for k, (name, segment) in enumerate(hemiplegic_tasks(plan.hemi_task_s)):
            rec = gait.simulate(subject, [replace(segment)], seed=50_000 + 100 * s + k)
            for side in range(2):
                hemi.setdefault(name, []).append(recording_rmse(models[side], rec, side))
                hemi.setdefault(SIDES[side], []).append(recording_rmse(models[side], rec, side))
    task_names = [n for n, _ in hemiplegic_tasks(1.0)]
    wall = time.perf_counter() - t0

    out_dir.mkdir(parents=True, exist_ok=True)
    for side, model in enumerate(models):
        model.save(out_dir / f"{SIDES[side]}.pt", extra={"seed": seed, "side": SIDES[side]})
    export_frozen_models(out_dir)
    manifold.save(out_dir / "manifold.json")
    metrics: dict[str, Any] = {
        "able_bodied_phase_rmse_pct": round(float(np.mean(val_rmse)), 3),
        "able_bodied_phase_rmse_pct_per_side": {
            s: round(v, 3) for s, v in zip(SIDES, val_rmse, strict=True)
        },
        "hemiplegic_phase_rmse_pct": round(
            float(np.mean([v for n in task_names for v in hemi[n]])), 3
        ),
        "hemiplegic_phase_rmse_pct_per_task": {
            n: round(float(np.mean(hemi[n])), 3) for n in task_names
        },
        "hemiplegic_phase_rmse_pct_per_side": {s: round(float(np.mean(hemi[s])), 3) for s in SIDES},
        "pca_explained_variance": round(float(manifold.explained_variance_ratio.sum()), 4),
        "pca_explained_variance_per_component": [
            round(float(v), 4) for v in manifold.explained_variance_ratio
        ],
        "able_bodied_silhouette": round(silhouette["conditions"], 4),
        "able_bodied_silhouette_by_task_mode": round(silhouette["task_mode"], 4),
        "able_bodied_silhouette_within_subject": round(silhouette["within_subject"], 4),
        "dataset": {
            "train_subjects": plan.train_subjects,
            "val_subjects": plan.val_subjects,
            "hours": round(hours, 2),
            "gait_cycles": n_cycles,
            "hemiplegic_subjects": plan.hemi_subjects,
        },
        "seed": seed,
        "epochs": plan.epochs,
        "threads": plan.threads,
        "training_wall_s": round(wall, 1),
        "paper": {
            "pca_explained_variance": 0.77,
            "able_bodied_silhouette": 0.15,
            "hemiplegic_first_task_phase_rmse_pct": 15.0,
        },
    }
    write_json(out_dir / "baseline_metrics.json", metrics)
    return metrics


# --- heel-strike offset correction (for --heel-strikes kinematic) ---------------------
def write_heel_strike_offset(
    out_dir: Path, subjects: int = 12, duration_s: float = 40.0, seed: int = 0
) -> dict[str, float]:
    """Fit the MFA-to-heel-contact interval on able-bodied training subjects; write JSON.

    The subjects are the baseline's own training namespace (``TRAIN_SEED_BASE``, the
    able-bodied population), walking the paper's training conditions
    (:func:`able_bodied_conditions`, steady ones only), so the correction never sees
    an evaluated (hemiplegic) subject's truth. Writes ``heel_strike_offset.json``.
    """
    from controller.control.gait_events import (
        HEEL_STRIKE_OFFSET_FILE,
        fit_contralateral_offset,
        fit_heel_strike_offset,
    )

    pairs = []
    triples = []
    conds = [c for c in able_bodied_conditions(duration_s) if not c[0].startswith("transition")]
    for i in range(subjects):
        subject = gait.make_subject("able-bodied", TRAIN_SEED_BASE + i)
        for k, (_, segments) in enumerate(conds):
            rec = gait.simulate(subject, segments, seed=seed * 100_000 + 1000 * i + k)
            for s in range(2):
                pairs.append((rec.hip_deg[:, s], rec.heel_strike_indices(s)))
                triples.append(
                    (rec.hip_deg[:, s], rec.hip_deg[:, 1 - s], rec.heel_strike_indices(s))
                )
    fit = fit_heel_strike_offset(pairs)
    # The contralateral extension maximum, fitted the same way on the same walks, given
    # the flexion-maximum offset just fitted (controller.control.gait_events.refine_heel_strikes).
    contra = fit_contralateral_offset(triples, fit["offset_fraction"])
    result = {
        **fit,
        **contra,
        "subjects": float(subjects),
        "population": "able-bodied (training seeds)",
        "method": "median (true heel strike - refined flexion maximum) / stride",
        "contra_method": "median (true heel strike - contralateral extension maximum) / "
        "stride; agree_fraction: 3 robust SDs of the two estimates' disagreement",
    }
    write_json(Path(out_dir) / HEEL_STRIKE_OFFSET_FILE, result)
    return fit


# --- manifold_ridge's proximal weight ----------------------------------------------------
#: The ``ridge_alpha`` values :func:`fit_ridge_alpha` tries: a factor of ~3 apart over
#: five decades, around the issue's prototype (0.01).
RIDGE_ALPHA_GRID = (1.0, 0.3, 0.1, 0.03, 0.01, 0.003, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5)
#: :func:`fit_ridge_alpha` takes the largest value scoring within this fraction of the best.
RIDGE_ALPHA_TOLERANCE = 0.01


def choose_ridge(
    scores: dict[tuple[str, float], float], tolerance: float = RIDGE_ALPHA_TOLERANCE
) -> tuple[str, float]:
    """:func:`fit_ridge_alpha`'s rule on (history, alpha) -> score (lower is better):
    the history of the lowest score, and its largest alpha within ``tolerance`` of it."""
    (history, _), best = min(scores.items(), key=lambda kv: kv[1])
    within = best * (1.0 + tolerance)
    return history, max(a for (h, a), v in scores.items() if h == history and v <= within)


def fit_ridge_alpha(
    cfg: Config,
    models_dir: Path,
    protocol: Any,
    subjects: int = 3,
    grid: Iterable[float] = RIDGE_ALPHA_GRID,
    histories: Iterable[str] = ("newest", "all"),
) -> dict[str, Any]:
    """The rule that sets ``adaptation.ridge_alpha`` and ``ridge_history``, on
    able-bodied people only.

    The baseline's held-out validation subjects (``VAL_SEED_BASE``: never trained on,
    never a patient) walk ``protocol`` with the able-bodied population in place of its
    own; ``manifold_ridge`` streams it at each ``grid`` value and bin history, and the
    pair is scored by its mean torque RMSE over the two test modes (adaptive and
    retention, equal weight: the method must both follow and keep). The history with
    the lowest score wins; its ``alpha`` is the largest within
    :data:`RIDGE_ALPHA_TOLERANCE` of that history's best score. The curve has a flat
    bottom towards small values (measured: 0.1 % between 1e-3 and 1e-5), so the plain
    argmin would sit at whatever edge the grid has; like the one-standard-error rule,
    this takes the most cautious head (the one that moves least per update) that fits
    as well. Returns every pair's figures and the choice.
    """
    from dataclasses import replace as dc_replace

    from controller.research.evaluation import (
        Baseline,
        SubjectOutcome,
        load_profiles,
        prepare_subject,
        run_prepared,
        summarise,
    )

    able = dc_replace(protocol, population="able-bodied")
    baseline = Baseline.load(models_dir)
    profiles = load_profiles(cfg)
    prepared = [prepare_subject(able, baseline, VAL_SEED_BASE + i) for i in range(subjects)]
    rows: dict[str, dict[str, float]] = {}
    cells = [(h, float(a)) for h in histories for a in grid]
    for history, alpha in cells:
        ad = dc_replace(
            cfg.adaptation, method="manifold_ridge", ridge_alpha=alpha, ridge_history=history
        )
        c = dc_replace(cfg, adaptation=ad)
        outcomes = [
            SubjectOutcome(
                p.subject,
                run_prepared(c, able, baseline, profiles, p, "manifold_ridge"),
                p.latents,
                p.simulated_s,
            )
            for p in prepared
        ]
        m = summarise(outcomes, ["manifold_ridge"], able)["manifold_ridge"]
        adaptive, retention = m["torque_rmse_nm"], m["retention"]["torque_rmse_nm"]
        rows[f"{history} {alpha!r}"] = {
            "adaptive_torque_rmse_nm": adaptive,
            "retention_torque_rmse_nm": retention,
            "score": round((adaptive + retention) / 2.0, 5),
        }
    history, alpha = choose_ridge({(h, a): rows[f"{h} {a!r}"]["score"] for h, a in cells})
    return {
        "ridge_history": history,
        "ridge_alpha": alpha,
        "by_cell": rows,
        "subjects": [VAL_SEED_BASE + i for i in range(subjects)],
        "population": "able-bodied (the baseline's validation seeds)",
        "protocol": able.name,
        "rule": "score: mean torque RMSE of the adaptive and retention tests; the "
        "history with the lowest score, the largest alpha within "
        f"{RIDGE_ALPHA_TOLERANCE:.0%} of its best",
    }
