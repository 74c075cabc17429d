"""Results of ``hipexo evaluate``: statistics, the paper's tables side by side, figures.

The statistics follow the paper ("Statistical Analysis"): a two-way ANOVA (method x
forgetting-testing pair) on torque RMSE, then per-pair paired t-tests between the
methods with Bonferroni correction. Task labels appear here only after the fact, to
describe the manifold and the replay distribution; the label-free methods never see
them.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from scipy import stats  # noqa: E402
from sklearn.metrics import silhouette_score  # noqa: E402

from controller.research.evaluation import SubjectOutcome  # noqa: E402
from controller.research.protocol import PAIR_NAMES, PAPER_PAIR_IMPROVEMENT_PCT  # noqa: E402

#: Subjects for whom manifold replay was worse, per forgetting-testing pair (the paper).
PAPER_SUBJECTS_WORSE: tuple[int, ...] = (1, 3, 0, 5, 0)
PAPER = {
    "torque_improvement_pct": 40.0,
    "phase_improvement_pct": 60.0,
    "first_task_phase_rmse_pct": 15.0,
    "later_tasks_phase_rmse_pct": "< 10",
    "update_latency_s": "1.5 ± 0.3 s (max < 3 s), Jetson Orin Nano, K = 4",
    "silhouette_hemiplegic": "0.08 ± 0.09",
    "subjects_worse": PAPER_SUBJECTS_WORSE,
}
METHOD_COLOURS = {
    "no_replay": "#9e9e9e",
    "manifold_replay": "#1f77b4",
    "random_replay": "#ff7f0e",
    "task_label_replay": "#2ca02c",
    "no_replay_matched": "#616161",
    "oracle_replay": "#9467bd",
    "manifold_ridge": "#d62728",
    "head_lstsq_bound": "#000000",
}
#: What each reference method controls for, in report.md's comparison table.
REFERENCE_NOTES = {
    "no_replay": "the paper's baseline (about 1/5 of the Adam steps)",
    "no_replay_matched": "no replay, same Adam steps per update as K = 4",
    "random_replay": "replay of K random past samples (reservoir)",
    "task_label_replay": "task labels, each task's newest two cycles only",
    "oracle_replay": "task labels, whole-history reservoir per task, same Adam steps as "
    "no_replay_matched (informed replay, not a bound)",
    "manifold_ridge": "manifold bins as sufficient statistics, one proximal ridge solve over "
    "every bin per update (no Adam steps)",
    "head_lstsq_bound": "head fitted offline by least squares on all the patient's labelled "
    "data (the bound of head adaptation; never adapts)",
}


def _mode(methods: dict[str, Any], retention: bool) -> dict[str, Any]:
    """The methods' figures of one test mode (retention: ``methods.<name>.retention``)."""
    return {k: v["retention"] for k, v in methods.items()} if retention else methods


def comparisons(
    methods: dict[str, Any], ours: str = "manifold_replay", retention: bool = False
) -> dict[str, Any]:
    """Manifold replay's reduction (%) of torque and phase RMSE against every other method.

    Positive = manifold replay is better. Paired over subjects: the per-subject mean
    over the testing pairs, and how many subjects manifold replay made worse.
    """
    if ours not in methods:
        return {}
    methods = _mode(methods, retention)
    out: dict[str, Any] = {}
    for base in methods:
        if base == ours:
            continue
        b, o = methods[base], methods[ours]
        row: dict[str, Any] = {
            "torque_rmse_nm": b["torque_rmse_nm"],
            "torque_rmse_reduction_pct": round(
                100.0 * (1.0 - o["torque_rmse_nm"] / b["torque_rmse_nm"]), 2
            ),
            "phase_rmse_reduction_pct": round(
                100.0 * (1.0 - o["phase_rmse_pct"] / b["phase_rmse_pct"]), 2
            ),
        }
        try:
            arr, _ = _torque_matrix(methods, [base, ours])
            per_subject = arr.mean(axis=1)  # (2, subjects)
            row["subjects_worse"] = int(np.sum(per_subject[1] > per_subject[0]))
            if per_subject.shape[1] > 1 and np.any(per_subject[0] != per_subject[1]):
                row["p_paired"] = float(stats.ttest_rel(per_subject[1], per_subject[0]).pvalue)
        except (KeyError, IndexError):
            pass
        out[base] = row
    return out


def two_way_anova(values: np.ndarray) -> dict[str, dict[str, float]]:
    """Balanced two-way ANOVA with replication; values[a, b, n] (method, pair, subject)."""
    a, b, n = values.shape
    grand = values.mean()
    cell = values.mean(axis=2)
    ma, mb = values.mean(axis=(1, 2)), values.mean(axis=(0, 2))
    ss_a = b * n * np.sum((ma - grand) ** 2)
    ss_b = a * n * np.sum((mb - grand) ** 2)
    ss_ab = n * np.sum((cell - ma[:, None] - mb[None, :] + grand) ** 2)
    ss_e = np.sum((values - cell[..., None]) ** 2)
    df = {"method": a - 1, "pair": b - 1, "interaction": (a - 1) * (b - 1)}
    df_e = a * b * (n - 1)
    ms_e = ss_e / df_e if df_e else float("nan")
    out = {}
    for name, ss in (("method", ss_a), ("pair", ss_b), ("interaction", ss_ab)):
        f = (ss / df[name]) / ms_e if df[name] and ms_e > 0 else float("nan")
        p = float(stats.f.sf(f, df[name], df_e)) if np.isfinite(f) else float("nan")
        out[name] = {"df": df[name], "df_error": df_e, "F": float(f), "p": p}
    return out


def _torque_matrix(methods: dict[str, Any], names: list[str]) -> tuple[np.ndarray, list[str]]:
    pairs = [p for p in PAIR_NAMES if p in methods[names[0]]["pairs"]]
    subjects = list(methods[names[0]]["pairs"][pairs[0]]["per_subject_torque_rmse_nm"])
    arr = np.array(
        [
            [
                [methods[m]["pairs"][p]["per_subject_torque_rmse_nm"][s] for s in subjects]
                for p in pairs
            ]
            for m in names
        ]
    )
    return arr, pairs


def statistics(
    methods: dict[str, Any], retention: bool = False, base_name: str = "no_replay"
) -> dict[str, Any] | None:
    """The paper's statistics (two-way ANOVA, per-pair paired t with Bonferroni) of
    manifold replay against ``base_name`` in one test mode."""
    if "manifold_replay" not in methods or base_name not in methods:
        return None
    methods = _mode(methods, retention)
    arr, pairs = _torque_matrix(methods, [base_name, "manifold_replay"])
    out: dict[str, Any] = {"anova_torque_rmse": two_way_anova(arr), "pairs": {}}
    for j, pair in enumerate(pairs):
        base, ours = arr[0, j], arr[1, j]
        if len(base) > 1 and np.any(base != ours):
            t, p = stats.ttest_rel(ours, base)
        else:
            t, p = float("nan"), float("nan")
        out["pairs"][pair] = {
            "t": float(t),
            "p": float(p),
            "p_bonferroni": float(min(1.0, p * len(pairs))) if np.isfinite(p) else float("nan"),
            "subjects_worse": int(np.sum(ours > base)),
            "mean_worse_by_nm": float(np.mean((ours - base)[ours > base]))
            if np.any(ours > base)
            else 0.0,
            "improvement_pct": float(100.0 * (1.0 - ours.mean() / base.mean())),
        }
    return out


def silhouettes(outcomes: list[SubjectOutcome]) -> dict[str, float]:
    """Per-subject silhouette of the personalization tasks in the latent space."""
    out = {}
    for o in sorted(outcomes, key=lambda o: o.subject):
        z = np.concatenate(list(o.latents.values()))
        labels = np.concatenate([[k] * len(v) for k, v in o.latents.items()])
        z = (z - z.mean(axis=0)) / z.std(axis=0)
        out[str(o.subject)] = float(silhouette_score(z, labels)) if len(set(labels)) > 1 else 0.0
    return out


def replay_distribution(
    outcomes: list[SubjectOutcome], method: str = "manifold_replay"
) -> dict[str, dict[str, int]]:
    """Replayed bins by their (post hoc) task label during each forgetting trial."""
    dist: dict[str, Counter[str]] = {}
    for o in outcomes:
        for r in o.runs:
            if r.method != method:
                continue
            for t in r.trials:
                if t.phase == "forgetting":
                    dist.setdefault(t.task, Counter()).update(t.replayed_tasks)
    return {k: dict(sorted(v.items())) for k, v in dist.items()}


# --- figures ----------------------------------------------------------------------
def _fig_personalization(
    results: dict[str, Any], out: Path, outcomes: list[SubjectOutcome]
) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for m, v in results["methods"].items():
        tasks = v["personalization_tasks"]
        per_subject = np.array(
            [
                [
                    np.mean(
                        [
                            np.mean(t.phase_rmse_pct)
                            for r in o.runs
                            if r.method == m
                            for t in r.trials
                            if t.phase == "personalization" and t.task == name
                        ]
                    )
                    for name in tasks
                ]
                for o in outcomes
            ]
        )
        mean, sd = per_subject.mean(0), per_subject.std(0)
        x = np.arange(1, len(tasks) + 1)
        ax.errorbar(x, mean, yerr=sd, marker="o", capsize=3, label=m, color=METHOD_COLOURS.get(m))
        ax.set_xticks(x, [f"{i}\n{t}" for i, t in zip(x, tasks, strict=True)], fontsize=8)
    ax.axhline(10, ls=":", c="k", lw=0.8)
    ax.set_ylabel("gait phase RMSE (%)")
    ax.set_title("Personalization on novel tasks (mean ± SD over subjects)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "personalization.png", dpi=120)
    plt.close(fig)


def _fig_pairs(results: dict[str, Any], out: Path) -> None:
    methods = results["methods"]
    names = list(methods)
    pairs = [p for p in PAIR_NAMES if p in methods[names[0]]["pairs"]]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(names)
    rng = np.random.default_rng(0)
    for i, m in enumerate(names):
        x = np.arange(len(pairs)) + (i - (len(names) - 1) / 2) * width
        means = [methods[m]["pairs"][p]["torque_rmse_nm"] for p in pairs]
        ax.bar(x, means, width, label=m, color=METHOD_COLOURS.get(m), alpha=0.8)
        for xi, p in zip(x, pairs, strict=True):
            vals = list(methods[m]["pairs"][p]["per_subject_torque_rmse_nm"].values())
            ax.scatter(
                xi + rng.uniform(-width / 5, width / 5, len(vals)), vals, s=8, c="k", zorder=3
            )
            ax.text(
                xi,
                0.02,
                f"{methods[m]['pairs'][p]['phase_rmse_pct']:.1f}%",
                ha="center",
                va="bottom",
                fontsize=7,
                color="white",
                rotation=90,
            )
    ax.set_xticks(np.arange(len(pairs)), [p.replace(", ", ",\n") for p in pairs], fontsize=8)
    ax.set_ylabel("torque RMSE (N·m)")
    ax.set_title(
        "Testing after forgetting: torque RMSE per pair (dots: subjects; text: phase RMSE)"
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "pairs.png", dpi=120)
    plt.close(fig)


def _ellipse(ax: Any, pts: np.ndarray, colour: Any) -> None:
    if len(pts) < 3:
        return
    cov = np.cov(pts.T)
    vals, vecs = np.linalg.eigh(cov)
    scale = np.sqrt(stats.chi2.ppf(0.90, 2) * np.maximum(vals, 1e-12))
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    ax.add_patch(
        Ellipse(
            pts.mean(0), 2 * scale[1], 2 * scale[0], angle=angle, fill=False, color=colour, lw=1
        )
    )


def _fig_manifold(results: dict[str, Any], outcomes: list[SubjectOutcome], out: Path) -> None:
    sil = results["silhouette"]["per_subject"]
    order = sorted(sil, key=lambda s: sil[s], reverse=True)
    # Best, median and worst separated subject, each once (one or two subjects: fewer).
    picks = list(dict.fromkeys([order[0], order[len(order) // 2], order[-1]]))
    fig, axes = plt.subplots(
        2, len(picks), figsize=(4 * len(picks), 7), squeeze=False, layout="constrained"
    )
    by_id = {str(o.subject): o for o in outcomes}
    cmap = plt.get_cmap("tab10")
    for col, sid in enumerate(picks):
        o = by_id[sid]
        for k, (task, z) in enumerate(o.latents.items()):
            c = cmap(k)
            for row, (i, j) in enumerate(((0, 1), (0, 2))):
                ax = axes[row, col]
                ax.scatter(z[:, i], z[:, j], s=6, color=c, label=task if row == 0 else None)
                _ellipse(ax, z[:, [i, j]], c)
                ax.set_xlabel("PC1 (deg)")
                ax.set_ylabel("PC2 (deg)" if j == 1 else "cycle duration (s)")
        axes[0, col].set_title(f"subject {sid}: silhouette {_num(sil[sid], 2)}")
    # The key below the panels, outside every axes: it never covers a point.
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=8)
    fig.suptitle("Gait manifold of the personalization tasks (ellipses: 90 %)")
    fig.savefig(out / "manifold.png", dpi=120)
    plt.close(fig)


def _fig_replay(results: dict[str, Any], out: Path) -> None:
    dist = results["replay_distribution"]
    if not dist:
        return
    fig, axes = plt.subplots(
        1, len(dist), figsize=(4 * len(dist), 3.8), squeeze=False, layout="constrained"
    )
    for ax, (forget, counts) in zip(axes[0], dist.items(), strict=True):
        tasks = list(counts)
        ax.bar(
            tasks,
            [counts[t] for t in tasks],
            color=["#d62728" if t == forget else "#1f77b4" for t in tasks],
        )
        # Short titles: each panel is 4 inches wide; what they share is the suptitle.
        ax.set_title(f"forgetting on {forget}", fontsize=10)
        ax.tick_params(axis="x", labelsize=8, rotation=30)
        ax.set_ylabel("replayed bins")
    fig.suptitle("Replayed bins by task during forgetting (red: the ongoing task)")
    fig.savefig(out / "replay_distribution.png", dpi=120)
    plt.close(fig)


def _fig_latency(
    outcomes: list[SubjectOutcome], out: Path, method: str = "manifold_replay"
) -> None:
    fig, ax = plt.subplots(figsize=(7.5, 3.5), layout="constrained")
    cmap = plt.get_cmap("tab10")
    all_t, all_l = [], []
    for i, o in enumerate(sorted(outcomes, key=lambda o: o.subject)):
        label: str | None = f"subject {o.subject}"  # one key entry per subject
        for r in o.runs:
            if r.method == method:
                ax.scatter(
                    r.update_time_s, r.latency_ms, s=3, color=cmap(i % 10), alpha=0.5, label=label
                )
                label = None
                all_t += r.update_time_s
                all_l += r.latency_ms
    if all_t:
        t, lat = np.array(all_t), np.array(all_l)
        edges = np.linspace(0, t.max(), 40)
        idx = np.digitize(t, edges)
        centres = [(edges[k - 1] + edges[k]) / 2 for k in range(1, len(edges)) if np.any(idx == k)]
        means = [lat[idx == k].mean() for k in range(1, len(edges)) if np.any(idx == k)]
        ax.plot(centres, means, c="k", lw=1.5, label="mean")
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, markerscale=3)
    ax.set_xlabel("time in forgetting case (s)")
    ax.set_ylabel("update latency (ms)")
    ax.set_title(f"Update latency ({method}; a dot per update)")
    fig.savefig(out / "update_latency.png", dpi=120)
    plt.close(fig)


def figures(results: dict[str, Any], outcomes: list[SubjectOutcome], out: Path) -> list[str]:
    _fig_personalization(results, out, outcomes)
    _fig_pairs(results, out)
    _fig_manifold(results, outcomes, out)
    _fig_replay(results, out)
    if any(r.method == "manifold_replay" for o in outcomes for r in o.runs):
        _fig_latency(outcomes, out)
    return sorted(p.name for p in out.glob("*.png"))


# --- markdown -------------------------------------------------------------------
#: The one minus sign of the report's numbers (U+2212), in prose and tables alike.
MINUS = "\u2212"


def _missing(x: Any) -> bool:
    return x is None or (isinstance(x, float) and not np.isfinite(x))


def _num(x: float, nd: int) -> str:
    """``x`` to ``nd`` decimals, negative with a real minus sign ("−0" never)."""
    text = f"{x:.{nd}f}"
    if text.lstrip("-").strip("0.") == "":
        text = text.lstrip("-")
    return text.replace("-", MINUS)


def _fmt(x: Any, nd: int = 2) -> str:
    return "–" if _missing(x) else _num(x, nd)


def _change(reduction_pct: Any, nd: int = 1) -> str:
    """A reduction (%) as the signed change it is: 27 -> "−27 %", -1 -> "+1 %"."""
    if _missing(reduction_pct):
        return "–"
    text = _num(-reduction_pct, nd)
    return f"{text if text.startswith(MINUS) or text.strip('0.') == '' else '+' + text} %"


def _p(p: Any) -> str:
    """A p-value as printed: "p < 0.001" below a thousandth, else three decimals."""
    if _missing(p):
        return "p –"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def _p_cell(p: Any) -> str:
    """A p-value in a table whose heading says p: "< 0.001" or "0.012"."""
    return _p(p).removeprefix("p ").removeprefix("= ")


def markdown(results: dict[str, Any], command: str) -> str:
    m = results["methods"]
    names = list(m)
    lines = _md_header(results, command)
    lines += _md_testing_phase(m, names)
    lines += _md_fairness(m, names)
    lines += _md_improvements(results)
    lines += _md_comparisons(results)
    lines += _md_retention_pairs(results)
    lines += _md_heel_strikes(results)
    lines += _md_pairs(m, names, results.get("statistics"))
    lines += _md_personalization(m, names)
    lines += _md_latency(m, names)
    lines += _md_manifold(results["silhouette"])
    lines += _md_replay_distribution(results.get("replay_distribution") or {})
    lines += _md_events(results.get("events"))
    lines += ["", "## Figures", ""] + [f"![{p}]({p})" for p in results.get("figures", [])]
    return "\n".join(lines) + "\n"


#: The rows of the events table: results.json key, what it is, its unit.
EVENT_ROWS = (
    ("torque_standing_rms_nm", "torque while standing, RMS (0.5 s after the last step on)", "N·m"),
    ("torque_standing_rms_nm_ungated", "the same without gating", "N·m"),
    ("torque_standing_peak_nm", "torque while standing, peak", "N·m"),
    ("torque_standing_peak_nm_ungated", "the same without gating", "N·m"),
    ("wrong_direction_impulse_ratio", "wrong-direction impulse in trips, gated / ungated", ""),
    ("steady_impulse_ratio", "assistance delivered in steady walking, gated / ungated", ""),
    ("detection_f1", "detection F1 of stops and trips (event level)", ""),
    ("false_holds_per_10min", "false holds per 10 min of steady walking", ""),
    ("disengage_s", "last step to torque off, mean", "s"),
    ("disengage_s_max", "last step to torque off, worst", "s"),
    ("reengage_s", "walking resumed to full assistance, mean", "s"),
)


def _md_events(events: dict[str, Any] | None) -> list[str]:
    """Patients who stop, trip and change speed: the gate's figures per method."""
    if not events:
        return []
    names = list(events)
    lines = [
        "",
        "## Patients who stop, trip and change speed",
        "",
        "The loop's assist gate (controller/control/assist.py) over every trial with events, "
        "on each method's estimates (controller/research/events.py).",
        "",
        "| | " + " | ".join(names) + " |",
        "| --- |" + " --- |" * len(names),
    ]
    for key, label, unit in EVENT_ROWS:
        cells = []
        for n in names:
            v = events[n].get(key)
            cells.append("–" if v is None else f"{v:.3f}{' ' + unit if unit else ''}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _md_header(results: dict[str, Any], command: str) -> list[str]:
    return [
        f"# hipexo evaluate — protocol `{results['protocol']}`",
        "",
        f"`{command}`",
        "",
        f"{results['subjects']} simulated {results['population']} subjects, "
        f"seed {results['seed']}; "
        f"{results['simulated_s'] / 3600:.2f} h of walking simulated in {results['wall_s']:.1f} s "
        f"({results['realtime_factor']:.0f}x real time).",
    ]


def _md_testing_phase(m: dict[str, Any], names: list[str]) -> list[str]:
    return [
        "",
        "## Testing phase (after forgetting), ours beside the paper",
        "",
        "| | " + " | ".join(names) + " | paper |",
        "| --- | " + " | ".join("---" for _ in names) + " | --- |",
        "| adaptive test: torque RMSE (N·m) | "
        + " | ".join(_fmt(m[n]["torque_rmse_nm"], 3) for n in names)
        + " | – |",
        "| adaptive test: phase RMSE (%) | "
        + " | ".join(_fmt(m[n]["phase_rmse_pct"]) for n in names)
        + " | – |",
        "| retention test: torque RMSE (N·m) | "
        + " | ".join(_fmt(m[n]["retention"]["torque_rmse_nm"], 3) for n in names)
        + " | – |",
        "| retention test: phase RMSE (%) | "
        + " | ".join(_fmt(m[n]["retention"]["phase_rmse_pct"]) for n in names)
        + " | – |",
        "",
        "Adaptive test (the paper's): testing trials keep adapting while they are scored, "
        "so it measures re-adaptation as much as retention. Retention test: every testing "
        "trial is scored with the head the forgetting trial left, frozen.",
    ]


def _md_fairness(m: dict[str, Any], names: list[str]) -> list[str]:
    lines = [
        "",
        "## Fairness: what each update costs",
        "",
        "| method | updates | skipped by the gate | Adam steps per update |",
        "| --- | --- | --- | --- |",
    ]
    for n in names:
        lines.append(
            f"| {n} | {m[n]['updates']} | {m[n].get('skipped_updates', 0)} "
            f"| {_fmt(m[n].get('steps_per_update'), 1)} |"
        )
    return lines


def _md_improvements(results: dict[str, Any]) -> list[str]:
    """Manifold replay against no replay in one sentence per test, where both ran."""
    lines: list[str] = []
    imp = results.get("improvement_pct")
    if imp:
        lines += [
            "",
            f"**Manifold replay vs no replay:** torque RMSE {_change(imp['torque_rmse'])} "
            f"(paper {MINUS}40 %), phase RMSE {_change(imp['phase_rmse'])} "
            f"(paper {MINUS}60 %).",
        ]
    ret = results.get("retention") or {}
    rimp = ret.get("improvement_pct")
    if rimp:
        lines += [
            "",
            f"**Retention test, manifold replay vs no replay:** torque RMSE "
            f"{_change(rimp['torque_rmse'])}, phase RMSE {_change(rimp['phase_rmse'])}.",
        ]
    return lines


def _md_comparisons(results: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    ret = results.get("retention") or {}
    for title, comp in (
        ("adaptive test", results.get("comparisons") or {}),
        ("retention test", ret.get("comparisons") or {}),
    ):
        if not comp:
            continue
        lines += [
            "",
            f"## Manifold replay against each reference ({title})",
            "",
            "| reference | what it controls for | its torque RMSE (N·m) | manifold replay: "
            "torque RMSE | phase RMSE | subjects worse | p (paired t, subjects) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for base, c in comp.items():
            t, p = c["torque_rmse_reduction_pct"], c["phase_rmse_reduction_pct"]
            lines.append(
                f"| {base} | {REFERENCE_NOTES.get(base, '')} | {_fmt(c['torque_rmse_nm'], 3)} "
                f"| {_change(t)} | {_change(p)} | {c.get('subjects_worse', '–')} "
                f"| {_p_cell(c.get('p_paired'))} |"
            )
    return lines


def _md_retention_pairs(results: dict[str, Any]) -> list[str]:
    rst = (results.get("retention") or {}).get("statistics")
    if not rst:
        return []
    lines = [
        "",
        "## Retention test per pair (manifold replay vs no replay)",
        "",
        "| pair | improvement | subjects worse | p (Bonferroni) |",
        "| --- | --- | --- | --- |",
    ]
    for pair, ps in rst["pairs"].items():
        lines.append(
            f"| {pair} | {_change(ps['improvement_pct'], 0)} | {ps['subjects_worse']} "
            f"| {_p_cell(ps['p_bonferroni'])} |"
        )
    lines += ["", "Two-way ANOVA (retention test, torque RMSE):", ""]
    lines += [
        f"- {eff}: F({v['df']}, {v['df_error']}) = {_fmt(v['F'])}, {_p(v['p'])}"
        for eff, v in rst["anova_torque_rmse"].items()
    ]
    return lines


def _md_heel_strikes(results: dict[str, Any]) -> list[str]:
    ht = results.get("heel_strike_timing")
    if not ht:
        return []
    return [
        "",
        f"## Heel strikes: `{results.get('heel_strikes')}`"
        + (" (fused with the other hip)" if results.get("contralateral_fusion") else "")
        + " against the force plate",
        "",
        "Timing error of the labels the adaptation used (detected − true; negative = "
        "early), testing and personalization trials of every subject, both sides:",
        "",
        f"bias {_fmt(ht['mean_ms'], 1)} ms, SD {_fmt(ht['sd_ms'], 1)} ms "
        f"({_fmt(ht['mean_pct'], 2)} ± {_fmt(ht['sd_pct'], 2)} % of the stride), "
        f"{ht['matched']} matched, {ht['missed']} missed, "
        f"{ht['false_positives']} false positives.",
    ]


def _md_pairs(m: dict[str, Any], names: list[str], st: dict[str, Any] | None) -> list[str]:
    """The per forgetting-testing pair table, with the paper's figures and the ANOVA
    when ``st`` (the adaptive test's statistics) is there."""
    lines = [
        "",
        "## Per forgetting–testing pair",
        "",
        "| pair | "
        + " | ".join(f"{n} torque (N·m) / phase (%)" for n in names)
        + (" | improvement (paper) | subjects worse (paper) | p (Bonferroni) |" if st else " |"),
        "| --- | " + " | ".join("---" for _ in names) + (" | --- | --- | --- |" if st else " |"),
    ]
    for j, pair in enumerate(PAIR_NAMES):
        if pair not in m[names[0]]["pairs"]:
            continue
        cells = [m[n]["pairs"][pair] for n in names]
        row = f"| {pair} | " + " | ".join(
            f"{_fmt(c['torque_rmse_nm'], 3)} / {_fmt(c['phase_rmse_pct'])}" for c in cells
        )
        if st:
            ps = st["pairs"][pair]
            row += (
                f" | {_change(ps['improvement_pct'], 0)} "
                f"({MINUS}{PAPER_PAIR_IMPROVEMENT_PCT[j]:.0f} %)"
                f" | {ps['subjects_worse']} ({PAPER_SUBJECTS_WORSE[j]})"
                f" | {_p_cell(ps['p_bonferroni'])} |"
            )
        else:
            row += " |"
        lines.append(row)
    if st:
        lines += [
            "",
            "Two-way ANOVA on torque RMSE (method × pair, subjects as replicates):",
            "",
            "| effect | df | F | p |",
            "| --- | --- | --- | --- |",
        ]
        for eff, v in st["anova_torque_rmse"].items():
            lines.append(
                f"| {eff} | {v['df']}, {v['df_error']} | {_fmt(v['F'])} | {_p_cell(v['p'])} |"
            )
    return lines


def _md_personalization(m: dict[str, Any], names: list[str]) -> list[str]:
    lines = [
        "",
        "## Personalization (phase RMSE %, mean over subjects, limbs and both cases)",
        "",
        "| task | " + " | ".join(names) + " |",
        "| --- | " + " | ".join("---" for _ in names) + " |",
    ]
    tasks = m[names[0]]["personalization_tasks"]
    for i, t in enumerate(tasks):
        lines.append(
            f"| {i + 1}. {t} | "
            + " | ".join(_fmt(m[n]["personalization_phase_rmse_pct"][i]) for n in names)
            + " |"
        )
    lines.append("")
    lines.append(
        "Paper: both methods start near 15 % on the first task and stay under 10 % after it."
    )
    return lines


def _md_latency(m: dict[str, Any], names: list[str]) -> list[str]:
    lines = [
        "",
        "## Update latency (ms per update, this machine)",
        "",
        "| method | updates | p50 | p99 | max |",
        "| --- | --- | --- | --- | --- |",
    ]
    for n in names:
        lat = m[n]["update_latency_ms"]
        lines.append(
            f"| {n} | {m[n]['updates']} | {_fmt(lat['p50'])} | {_fmt(lat['p99'])} "
            f"| {_fmt(lat['max'])} |"
        )
    lines.append("")
    lines.append(f"Paper: {PAPER['update_latency_s']}.")
    return lines


def _md_manifold(sil: dict[str, Any]) -> list[str]:
    return [
        "",
        "## Gait manifold",
        "",
        "Silhouette of the six personalization tasks per subject: "
        f"mean {_fmt(sil['mean'])} ± {_fmt(sil['sd'])} "
        f"(paper {PAPER['silhouette_hemiplegic']}); per subject: "
        + ", ".join(f"{k}: {_fmt(v)}" for k, v in sil["per_subject"].items())
        + ".",
    ]


def _md_replay_distribution(dist: dict[str, dict[str, int]]) -> list[str]:
    if not dist:
        return []
    lines = [
        "",
        "## Replay distribution during forgetting (manifold replay; labels used only here)",
        "",
    ]
    for forget, counts in dist.items():
        total = sum(counts.values()) or 1
        lines.append(
            f"- forgetting on **{forget}**: "
            + ", ".join(
                f"{t} {100 * c / total:.0f} %"
                for t, c in sorted(counts.items(), key=lambda kv: -kv[1])
            )
        )
    return lines
