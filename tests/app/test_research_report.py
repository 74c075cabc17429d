"""report.md and the research figures from a small, made-up evaluation (no simulation).

The numbers are chosen so the report meets what misprinted before: a pair where manifold
replay is worse (a negative improvement), p-values far below a thousandth, a negative
silhouette; one or two subjects for the figures.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest

from app import report
from controller.research.evaluation import MethodRun, SubjectOutcome
from controller.research.protocol import PAIR_NAMES, PAPER_PAIR_IMPROVEMENT_PCT

SUBJECTS = ("1", "2", "3", "4")
#: pyplot's own close (the tests replace it in the report to keep its figures).
CLOSE = plt.close


def _method(torque_by_pair: list[list[float]]) -> dict[str, Any]:
    pairs = {
        name: {
            "torque_rmse_nm": float(np.mean(per)),
            "phase_rmse_pct": 8.0,
            "per_subject_torque_rmse_nm": dict(zip(SUBJECTS, per, strict=True)),
        }
        for name, per in zip(PAIR_NAMES, torque_by_pair, strict=True)
    }
    torque = float(np.mean([p["torque_rmse_nm"] for p in pairs.values()]))
    return {
        "torque_rmse_nm": torque,
        "phase_rmse_pct": 8.0,
        "retention": {"torque_rmse_nm": torque, "phase_rmse_pct": 8.0, "pairs": pairs},
        "updates": 120,
        "skipped_updates": 0,
        "steps_per_update": 4.0,
        "pairs": pairs,
        "personalization_tasks": ["RA 5°", "RD 5°"],
        "personalization_phase_rmse_pct": [15.0, 9.0],
        "update_latency_ms": {"p50": 150.0, "p99": 300.0, "max": 400.0},
    }


@pytest.fixture
def results() -> dict[str, Any]:
    base = [[2.0, 2.1, 1.9, 2.0]] * 5
    # Pair 1: manifold replay 1 % worse; the others about 30 % better, nearly the same
    # for every subject (p far below 0.001).
    ours = [[2.02, 2.13, 1.91, 2.03]] + [[1.4, 1.48, 1.32, 1.41]] * 4
    methods = {"no_replay": _method(base), "manifold_replay": _method(ours)}
    comp = report.comparisons(methods)
    ours_t, base_t = methods["manifold_replay"], methods["no_replay"]
    return {
        "protocol": "paper",
        "subjects": len(SUBJECTS),
        "population": "hemiplegic",
        "seed": 3,
        "simulated_s": 7200.0,
        "wall_s": 60.0,
        "realtime_factor": 120.0,
        "methods": methods,
        "improvement_pct": {
            "torque_rmse": 100 * (1 - ours_t["torque_rmse_nm"] / base_t["torque_rmse_nm"]),
            "phase_rmse": 0.0,
        },
        "comparisons": comp,
        "statistics": report.statistics(methods),
        "retention": {
            "improvement_pct": {"torque_rmse": -1.5, "phase_rmse": 2.0},
            "comparisons": report.comparisons(methods, retention=True),
            "statistics": report.statistics(methods, retention=True),
        },
        "silhouette": {"mean": 0.05, "sd": 0.1, "per_subject": {"1": 0.2, "2": -0.07}},
        "replay_distribution": {"RA 5°": {"LG 1.0": 30, "RA 5°": 10}},
        "figures": [],
    }


def test_report_prints_signs_units_and_p_values_as_a_reader_reads_them(
    results: dict[str, Any],
) -> None:
    md = report.markdown(results, "hipexo evaluate --protocol paper")
    m = report.MINUS
    worse = results["statistics"]["pairs"][PAIR_NAMES[0]]["improvement_pct"]
    assert round(worse) == -1
    # The worse pair: +1 %, beside the paper's −43 % (never "−-1 %").
    assert f"+1 % ({m}{PAPER_PAIR_IMPROVEMENT_PCT[0]:.0f} %)" in md
    assert "−-" not in md and "+-" not in md and "-−" not in md
    # One minus sign: no ASCII hyphen-minus in front of a number anywhere.
    assert not re.search(r"(?<![\w/])-\d", md), re.findall(r".{20}(?<![\w/])-\d.{5}", md)
    assert f"2: {m}0.07" in md  # a negative silhouette
    # The sentences: a reduction is a negative change, a rise a positive one.
    imp = results["improvement_pct"]["torque_rmse"]
    assert imp > 20.0
    assert f"torque RMSE {m}{imp:.1f} % (paper {m}40 %), phase RMSE 0.0 %" in md
    assert f"torque RMSE +1.5 %, phase RMSE {m}2.0 %." in md
    # p-values: below a thousandth is "p < 0.001"; never four zeros.
    assert "0.0000" not in md
    assert "p < 0.001" in md and "| < 0.001 |" in md
    # The unit belongs to the latency, not to K.
    assert "K = 4 s" not in md
    assert "Paper: 1.5 ± 0.3 s (max < 3 s), Jetson Orin Nano, K = 4." in md


def _outcome(subject: int, rng: np.random.Generator) -> SubjectOutcome:
    run = MethodRun("manifold_replay", subject, "forgetting")
    run.update_time_s = list(np.linspace(0.0, 100.0, 30))
    run.latency_ms = list(150.0 + 20.0 * rng.standard_normal(30))
    latents = {t: rng.standard_normal((40, 3)) + k for k, t in enumerate(("LG 1.0", "RA 5°"))}
    return SubjectOutcome(subject=subject, runs=[run], latents=latents, simulated_s=100.0)


def _figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every figure the report closes, kept open for the test to inspect."""
    kept: list[Any] = []
    monkeypatch.setattr(report.plt, "close", kept.append)
    return kept


def _overlaps(a: Any, b: Any) -> bool:
    return bool(a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1)


def test_figures_draw_each_subject_once_keys_off_the_data_titles_whole(
    results: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(7)
    outcomes = [_outcome(1, rng), _outcome(2, rng)]
    kept = _figures(monkeypatch)
    report._fig_manifold(results, outcomes, tmp_path)
    report._fig_replay(results, tmp_path)
    report._fig_latency(outcomes, tmp_path)
    manifold, replay, latency = kept
    try:
        for fig in kept:
            fig.canvas.draw()
        r = manifold.canvas.get_renderer()
        # Two subjects: two columns, subject 1 once (it was the best, median and worst).
        titles = [ax.get_title() for ax in manifold.axes if ax.get_title()]
        assert titles == ["subject 1: silhouette 0.20", f"subject 2: silhouette {report.MINUS}0.07"]
        # The key is the figure's, outside every panel.
        (key,) = manifold.legends
        assert [t.get_text() for t in key.get_texts()] == ["LG 1.0", "RA 5°"]
        assert not any(ax.get_legend() for ax in manifold.axes)
        box = key.get_window_extent(r)
        assert not any(_overlaps(box, ax.get_window_extent(r)) for ax in manifold.axes)
        # Titles inside the figure, whole.
        for fig in (replay, manifold):
            edge = fig.bbox
            for ax in fig.axes:
                t = ax.title.get_window_extent(fig.canvas.get_renderer())
                assert edge.x0 <= t.x0 and t.x1 <= edge.x1 and t.y1 <= edge.y1, ax.get_title()
        # The latency figure has a key: a colour per subject and the mean.
        (lat_key,) = latency.legends
        assert [t.get_text() for t in lat_key.get_texts()] == ["subject 1", "subject 2", "mean"]
        box = lat_key.get_window_extent(latency.canvas.get_renderer())
        assert not _overlaps(box, latency.axes[0].get_window_extent(latency.canvas.get_renderer()))
    finally:
        for fig in kept:
            CLOSE(fig)
    for name in ("manifold.png", "replay_distribution.png", "update_latency.png"):
        assert (tmp_path / name).stat().st_size > 10_000
