"""hipexo evaluate / sweep as a researcher runs them: outputs, determinism, errors."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from app.cli import main
from controller.core.config import REPO_ROOT

PAPER = REPO_ROOT / "configs" / "protocols" / "paper.toml"


@pytest.fixture
def short_protocol(tmp_path: Path) -> Path:
    """The paper's protocol with durations cut ~10x, for fast end-to-end checks."""
    text = PAPER.read_text()
    for key, value in (
        ("stabilization_s", "3.0"),
        ("personalization_s", "12.0"),
        ("forgetting_s", "40.0"),
        ("testing_s", "6.0"),
    ):
        lines = [
            f"{key} = {value}" if ln.startswith(f"{key} =") else ln for ln in text.splitlines()
        ]
        text = "\n".join(lines) + "\n"
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def _evaluate(out: Path, protocol: Path | str, *extra: str) -> dict:
    argv = [
        "evaluate",
        "--protocol",
        str(protocol),
        "--subjects",
        "1",
        "--seed",
        "3",
        "--quiet",
        "--out",
        str(out),
        *extra,
    ]
    assert main(argv) == 0
    return json.loads((out / "results.json").read_text())


def test_evaluate_writes_results_report_and_figures(tmp_path: Path, short_protocol: Path) -> None:
    res = _evaluate(tmp_path / "a", short_protocol)
    for key in (
        "protocol",
        "subjects",
        "seed",
        "wall_s",
        "simulated_s",
        "methods",
        "improvement_pct",
    ):
        assert key in res
    assert res["subjects"] == 1 and res["seed"] == 3
    assert res["simulated_s"] == pytest.approx(2 * 2 * (6 * 15 + 43 + 5 * 9))
    for name in ("no_replay", "manifold_replay"):
        m = res["methods"][name]
        assert len(m["pairs"]) == 5 and len(m["personalization_phase_rmse_pct"]) == 6
        assert m["updates"] > 50
        assert (
            m["update_latency_ms"]["p50"]
            <= m["update_latency_ms"]["p99"]
            <= m["update_latency_ms"]["max"]
        )
        for pair in m["pairs"].values():
            assert pair["torque_rmse_nm"] > 0 and 0 < pair["phase_rmse_pct"] < 50
    imp = res["improvement_pct"]
    expect = 100 * (
        1
        - res["methods"]["manifold_replay"]["torque_rmse_nm"]
        / res["methods"]["no_replay"]["torque_rmse_nm"]
    )
    assert imp["torque_rmse"] == pytest.approx(expect, abs=0.01)
    report = (tmp_path / "a" / "report.md").read_text()
    lg = res["methods"]["manifold_replay"]["pairs"]["LG, different speed"]
    assert f"{lg['torque_rmse_nm']:.3f} / {lg['phase_rmse_pct']:.2f}" in report
    assert "ANOVA" in report and "Bonferroni" in report
    for fig in res["figures"]:
        img = mpimg.imread(tmp_path / "a" / fig)
        assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 0.01


def test_evaluate_is_deterministic_for_a_seed(tmp_path: Path, short_protocol: Path) -> None:
    a = _evaluate(tmp_path / "a", short_protocol, "--methods", "random_replay,task_label_replay")
    b = _evaluate(tmp_path / "b", short_protocol, "--methods", "random_replay,task_label_replay")
    for name in ("random_replay", "task_label_replay"):
        assert a["methods"][name]["pairs"] == b["methods"][name]["pairs"]
        assert (
            a["methods"][name]["personalization_phase_rmse_pct"]
            == b["methods"][name]["personalization_phase_rmse_pct"]
        )
    assert a["improvement_pct"] is None


def test_manifold_replay_forgets_less_than_no_replay_on_the_paper_protocol(tmp_path: Path) -> None:
    res = _evaluate(tmp_path / "p", "paper")
    ours, base = res["methods"]["manifold_replay"], res["methods"]["no_replay"]
    assert ours["phase_rmse_pct"] < base["phase_rmse_pct"]
    assert ours["torque_rmse_nm"] < base["torque_rmse_nm"]
    # Personalization lowers the error after the first novel task.
    assert (
        max(ours["personalization_phase_rmse_pct"][1:]) < ours["personalization_phase_rmse_pct"][0]
    )


def test_evaluate_data_adapts_over_a_recording(tmp_path: Path) -> None:
    csv_path = tmp_path / "walk.csv"
    assert (
        main(
            [
                "simulate",
                "--population",
                "hemiplegic",
                "--task",
                "LG",
                "--speed",
                "0.6",
                "--duration",
                "60",
                "--seed",
                "2",
                "--out",
                str(csv_path),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "evaluate",
                "--data",
                str(csv_path),
                "--methods",
                "manifold_replay",
                "--out",
                str(tmp_path / "d"),
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "d" / "results.json").read_text())
    m = res["methods"]["manifold_replay"]
    assert len(m["phase_rmse_pct_over_time"]) == 6
    assert m["last_window_phase_rmse_pct"] < m["first_window_phase_rmse_pct"]
    assert m["updates"] >= 20


def test_sweep_covers_the_papers_parameters(tmp_path: Path, short_protocol: Path) -> None:
    assert (
        main(
            [
                "sweep",
                "--protocol",
                str(short_protocol),
                "--subjects",
                "1",
                "--quiet",
                "--out",
                str(tmp_path / "s"),
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "s" / "sweep.json").read_text())
    rows = {r["setting"]: r for r in res["settings"]}
    assert set(rows) == {
        "cycles=1",
        "cycles=2",
        "cycles=3",
        "cycles=4",
        "K=0",
        "K=1",
        "K=2",
        "K=4",
        "K=8",
        "K=16",
        "lr=1e-05",
        "lr=2e-05",
        "lr=5e-05",
        "lr=0.0001",
        "lr=0.0002",
        "lr=0.0005",
        "lr=0.001",
    }
    assert rows["lr=0.001"]["learning_rate"] == 1e-3
    # A 100x larger rate moves the head further from the baseline: results differ.
    assert rows["lr=1e-05"]["testing_phase_rmse_pct"] != rows["lr=0.001"]["testing_phase_rmse_pct"]
    assert rows["cycles=1"]["updates"] > rows["cycles=4"]["updates"]
    assert rows["cycles=2"]["trigger_every_heel_strikes"] == 3
    assert mpimg.imread(tmp_path / "s" / "sweep.png").std() > 0.01


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["evaluate", "--methods", "magic"], "accepted: no_replay"),
        (["evaluate", "--protocol", "nowhere.toml"], "protocol not found"),
        (["evaluate", "--data", "/nonexistent.csv"], "recording not found"),
    ],
)
def test_evaluate_bad_input_is_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert main([*argv, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_evaluate_data_refuses_a_csv_that_is_not_the_simulate_format(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("t,a,b\n0,1,2\n")
    assert main(["evaluate", "--data", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "header must be" in capsys.readouterr().err


def test_evaluate_can_take_heel_strikes_from_the_hip_encoders(
    tmp_path: Path, short_protocol: Path
) -> None:
    plate = _evaluate(tmp_path / "f", short_protocol, "--methods", "manifold_replay")
    kin = _evaluate(
        tmp_path / "k",
        short_protocol,
        "--methods",
        "manifold_replay",
        "--heel-strikes",
        "kinematic",
    )
    assert kin["heel_strikes"] == "kinematic" and plate["heel_strikes"] == "force-plate"
    # Contralateral fusion is off by default ([heel_strikes] contralateral_fusion).
    assert kin["contralateral_fusion"] is False and plate["contralateral_fusion"] is False
    a, b = plate["methods"]["manifold_replay"], kin["methods"]["manifold_replay"]
    # Labels from detected strikes differ from the force plate's, so adaptation differs.
    assert a["pairs"] != b["pairs"]
    assert abs(a["updates"] - b["updates"]) < 0.1 * a["updates"]


def test_report_compares_manifold_replay_with_each_reference_and_reports_footswitch_timing(
    tmp_path: Path, short_protocol: Path
) -> None:
    res = _evaluate(
        tmp_path / "c",
        short_protocol,
        "--methods",
        "no_replay_matched,manifold_replay,oracle_replay",
        "--heel-strikes",
        "footswitch",
    )
    comp = res["comparisons"]
    assert set(comp) == {"no_replay_matched", "oracle_replay"}
    m = res["methods"]
    expected = 100.0 * (
        1.0 - m["manifold_replay"]["torque_rmse_nm"] / m["oracle_replay"]["torque_rmse_nm"]
    )
    assert comp["oracle_replay"]["torque_rmse_reduction_pct"] == pytest.approx(expected, abs=0.01)
    # The heel switch fires late on average (its modelled bias), and misses nothing.
    timing = res["heel_strike_timing"]
    assert 0.0 < timing["mean_ms"] < 40.0 and timing["missed"] <= 0.01 * timing["n_true"]
    text = (tmp_path / "c" / "report.md").read_text()
    assert "## Manifold replay against each reference" in text
    assert "| oracle_replay | task labels, whole-history reservoir" in text
    assert "## Heel strikes: `footswitch` against the force plate" in text
