"""The command line as a user meets it: CSV contract and clear errors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from controller.sim.gait import CSV_HEADER


def test_simulate_writes_the_csv_contract(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "walk.csv"
    argv = [
        "simulate",
        "--population",
        "hemiplegic",
        "--task",
        "RA",
        "--speed",
        "0.8",
        "--incline",
        "5",
        "--duration",
        "20",
        "--seed",
        "4",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    with out.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_HEADER
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (2000, 7)
    np.testing.assert_allclose(np.diff(data[:, 0]), 0.01, atol=1e-9)
    for phase_col, hs_col in ((3, 5), (4, 6)):
        strikes = np.flatnonzero(data[:, hs_col] == 1)
        assert set(np.unique(data[:, hs_col])) == {0.0, 1.0}
        assert np.all(data[strikes, phase_col] == 0.0)
        assert np.all((data[:, phase_col] >= 0) & (data[:, phase_col] < 100))
    # Same seed, same file.
    again = tmp_path / "again.csv"
    assert main([*argv[:-1], str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--task", "LG", "--speed", "2.5"], "0.2-1.4 m/s"),
        (["--task", "RD", "--speed", "0.8", "--incline", "15"], "incline"),
    ],
)
def test_simulate_refuses_bad_values_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    argv = [
        "simulate",
        "--population",
        "able-bodied",
        *args,
        "--duration",
        "5",
        "--out",
        str(tmp_path / "x.csv"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "x.csv").exists()


def test_recover_turns_a_truncated_recording_into_a_valid_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.recording.recorder import Recorder, read_recording, trial_metadata

    path = tmp_path / "t.mcap"
    meta = trial_metadata(subject_code="S", session_id=1, trial_id=1, config="{}")
    with Recorder(path, meta, compression="none") as rec:
        for i in range(2000):
            rec.record("/hip/angles", {"left_deg": float(i), "right_deg": -float(i)})
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["recover", str(cut), "--out", str(tmp_path / "fixed.mcap")]) == 0
    out = capsys.readouterr().out
    assert "recovered" in out and "lost" in out
    msgs = read_recording(tmp_path / "fixed.mcap")["/hip/angles"]
    assert 0 < len(msgs) < 2000
    assert [m["left_deg"] for _, m in msgs] == [float(i) for i in range(len(msgs))]
    assert main(["recover", str(tmp_path / "none.mcap")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert main(["recover", str(tmp_path / "junk.mcap")]) == 2


def test_report_names_a_data_dir_without_a_database(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HIPEXO_DATABASE_URL", raising=False)
    out = tmp_path / "visit.pdf"
    argv = ["report", "--session", "1", "--out", str(out), "--data-dir", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"no database in {tmp_path}" in err and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "hipexo.db").exists()  # nothing made
    with pytest.raises(SystemExit) as exit_:  # argparse: not a session number
        main(["report", "--session", "0", "--out", str(out)])
    assert exit_.value.code == 2 and "--session: must be at least 1" in capsys.readouterr().err
