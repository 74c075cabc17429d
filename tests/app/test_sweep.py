"""hipexo sweep --grid: rows per cell x seed x method, resume, the figure, bad grid files."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from app.cli import main
from app.research import ResearchError
from app.sweep import cell_config, parse_grid
from controller.core.config import REPO_ROOT, load_config

TINY = Path(__file__).parent / "data" / "tiny.toml"

GRID = """
subjects = 1
seeds = [0, 1]
methods = ["no_replay", "manifold_replay"]
[grid]
"adaptation.replay_k" = [1, 4]
"""


def _sweep(grid: Path, out: Path, *extra: str) -> int:
    argv = ["sweep", "--grid", str(grid), "--protocol", str(TINY), "--out", str(out)]
    return main([*argv, "--quiet", *extra])


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def first_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    d = tmp_path_factory.mktemp("sweep")
    grid = d / "grid.toml"
    grid.write_text(GRID)
    assert _sweep(grid, d / "out") == 0
    return grid, d / "out", (d / "out" / "results.csv").read_text()


def test_grid_writes_one_row_per_cell_seed_and_method(
    first_run: tuple[Path, Path, str], tmp_path: Path
) -> None:
    _grid, out, _text = first_run
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 * 2 * 2
    assert [(r["adaptation.replay_k"], r["seed"], r["method"]) for r in rows] == [
        (k, s, m) for k in ("1", "4") for s in ("0", "1") for m in ("no_replay", "manifold_replay")
    ]
    for r in rows:
        assert float(r["torque_rmse_nm"]) > 0 and 0 < float(r["phase_rmse_pct"]) < 50
        assert r["subjects"] == "1" and r["protocol"] == "tiny" and int(r["updates"]) > 10
    # K does not touch no_replay (same row values in both cells), but it does touch replay.
    by = {(r["adaptation.replay_k"], r["seed"], r["method"]): r for r in rows}
    assert (
        by["1", "0", "no_replay"]["torque_rmse_nm"] == by["4", "0", "no_replay"]["torque_rmse_nm"]
    )
    assert (
        by["1", "0", "manifold_replay"]["torque_rmse_nm"]
        != by["4", "0", "manifold_replay"]["torque_rmse_nm"]
    )
    img = mpimg.imread(out / "summary.png")
    assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 0.01


def test_a_row_equals_evaluate_with_that_config_and_seed(
    first_run: tuple[Path, Path, str], tmp_path: Path
) -> None:
    _grid, out, _text = first_run
    row = next(
        r
        for r in _rows(out / "results.csv")
        if r["adaptation.replay_k"] == "4" and r["seed"] == "1" and r["method"] == "manifold_replay"
    )
    argv = ["evaluate", "--protocol", str(TINY), "--subjects", "1", "--seed", "1", "--quiet"]
    assert main([*argv, "--out", str(tmp_path)]) == 0  # replay_k = 4 is the default config
    res = json.loads((tmp_path / "results.json").read_text())["methods"]["manifold_replay"]
    assert float(row["torque_rmse_nm"]) == res["torque_rmse_nm"]
    assert float(row["phase_rmse_pct"]) == res["phase_rmse_pct"]


def test_a_rerun_keeps_every_row_and_computes_nothing(
    first_run: tuple[Path, Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    grid, out, text = first_run
    assert _sweep(grid, out) == 0
    assert "8 rows (0 computed, 8 kept)" in capsys.readouterr().out
    assert (out / "results.csv").read_text() == text


def test_an_interrupted_sweep_resumes_with_only_the_missing_rows(
    first_run: tuple[Path, Path, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid, out, text = first_run
    lines = text.splitlines(keepends=True)
    (tmp_path / "results.csv").write_text("".join(lines[:-3]))  # the last 3 rows lost
    assert _sweep(grid, tmp_path) == 0
    assert "8 rows (3 computed, 5 kept)" in capsys.readouterr().out
    assert (tmp_path / "results.csv").read_text() == text


def test_a_wider_grid_reuses_the_rows_it_shares(
    first_run: tuple[Path, Path, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _grid, out, text = first_run
    (tmp_path / "results.csv").write_text(text)
    wider = tmp_path / "wider.toml"
    wider.write_text(GRID.replace("[1, 4]", "[1, 4, 8]").replace("[0, 1]", "[0]"))
    assert _sweep(wider, tmp_path) == 0
    assert "6 rows (2 computed, 4 kept)" in capsys.readouterr().out
    rows = _rows(tmp_path / "results.csv")
    # The grid's rows first, in grid order, then the earlier rows of seed 1, kept.
    assert [(r["adaptation.replay_k"], r["seed"]) for r in rows[:6]] == [
        (k, "0") for k in ("1", "1", "4", "4", "8", "8")
    ]
    assert len(rows) == 10 and {r["seed"] for r in rows[6:]} == {"1"}


def test_a_results_file_of_another_grid_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_text("adaptation.learning_rate,seed\n1e-4,0\n")
    assert _sweep(grid, tmp_path / "out") == 2
    assert "written by another grid" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (GRID + "\n", None),
        (GRID.replace("subjects = 1", "subjects = 1\ncohort = 3"), "unknown top-level key"),
        (GRID.replace("subjects = 1\n", ""), "'subjects' is missing"),
        (GRID.replace("subjects = 1", "subjects = 0"), "subjects must be an integer in 1..1000"),
        (GRID.replace("[0, 1]", "[0, 0]"), "seeds lists a value twice"),
        (GRID.replace('"no_replay", ', '"no_replay", "magic", '), "unknown method"),
        (GRID.replace("[1, 4]", "[]"), "'adaptation.replay_k' needs a non-empty list"),
        (GRID.replace('[grid]\n"adaptation.replay_k" = [1, 4]', "[grid]"), r"\[grid\] must be"),
        ('heel_strikes = "imu"\n' + GRID, "heel_strikes must be one of force-plate, kinematic"),
    ],
)
def test_grid_file_errors_name_what_is_wrong(text: str, message: str | None) -> None:
    import tomllib

    if message is None:
        assert parse_grid(tomllib.loads(text)).cells() == [
            {"adaptation.replay_k": 1},
            {"adaptation.replay_k": 4},
        ]
        return
    with pytest.raises(ResearchError, match=message):
        parse_grid(tomllib.loads(text))


def test_grid_keys_and_values_are_checked_against_the_config() -> None:
    cfg = load_config()
    assert cell_config(cfg, {}) == cfg  # every shipped config survives the round trip
    for path in sorted((REPO_ROOT / "configs").glob("*.toml")):
        other = load_config(path)
        assert cell_config(other, {}) == other, path
    assert cell_config(cfg, {"adaptation.replay_k": 1}).adaptation.replay_k == 1
    with pytest.raises(ResearchError, match=r"'adaptation.replay_kk'.*accepted here: .*replay_k"):
        cell_config(cfg, {"adaptation.replay_kk": 1})
    with pytest.raises(ResearchError, match="no config section 'adaption'"):
        cell_config(cfg, {"adaption.replay_k": 1})
    with pytest.raises(ResearchError, match="adaptation.replay_k must be an integer"):
        cell_config(cfg, {"adaptation.replay_k": "four"})
    with pytest.raises(ResearchError, match="torque_limit_nm must be in"):
        cell_config(cfg, {"control.torque_limit_nm": 40.0})


def test_cli_refuses_cohort_flags_beside_a_grid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID)
    assert _sweep(grid, tmp_path / "out", "--subjects", "3") == 2
    assert "set subjects and seeds in the grid file" in capsys.readouterr().err
    assert _sweep(tmp_path / "missing.toml", tmp_path / "out") == 2
    assert "grid file not found" in capsys.readouterr().err
