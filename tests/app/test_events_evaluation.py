"""hipexo evaluate on a protocol with events: the gate's figures beside the paper's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from controller.core.config import REPO_ROOT, load_config
from controller.research.evaluation import Baseline, prepare_subject
from controller.research.protocol import load_protocol

PROTOCOLS = REPO_ROOT / "configs" / "protocols"


def _short(tmp_path: Path, name: str) -> Path:
    """The protocol with its trials shortened (events past a trial's end are left out)."""
    text = (PROTOCOLS / f"{name}.toml").read_text()
    for key, value in (("personalization_s", "25.0"), ("forgetting_s", "70.0")):
        text = "\n".join(
            f"{key} = {value}" if ln.startswith(f"{key} =") else ln for ln in text.splitlines()
        )
    path = tmp_path / f"{name}-short.toml"
    path.write_text(text + "\n")
    return path


def test_evaluate_reports_the_gates_figures_on_a_protocol_with_events(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    argv = ["evaluate", "--protocol", str(_short(tmp_path, "paper-events")), "--subjects", "1"]
    argv += ["--seed", "0", "--methods", "manifold_replay", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    ev = res["events"]["manifold_replay"]
    # Ungated, the estimator pushes a standing patient's hips; gated, nothing.
    assert ev["torque_standing_rms_nm_ungated"] > 2.0
    assert ev["torque_standing_rms_nm"] <= 0.5
    assert ev["wrong_direction_impulse_ratio"] <= 0.5
    assert ev["steady_impulse_ratio"] >= 0.9
    assert ev["events_found"] >= 0.8 * (ev["events_found"] + ev["events_missed"])
    assert ev["disengage_s_max"] <= 0.5
    assert len(ev["confidence_by_trial"]) == 12
    assert "Patients who stop, trip and change speed" in (out / "report.md").read_text()


def test_the_papers_protocol_has_no_event_and_the_gate_never_interrupts_it(
    tmp_path: Path,
) -> None:
    """On steady walking the gate sees no stop: the schedule is never interrupted, so the
    paper's seeded figures are what they were (gating on changes no update)."""
    cfg = load_config()
    assert load_protocol("paper", PROTOCOLS).events == ()
    proto = load_protocol(str(_short(tmp_path, "paper")), PROTOCOLS)
    baseline = Baseline.load(cfg.resolve(cfg.paths.models_dir))
    for subject in (0, 1):
        prepared = prepare_subject(proto, baseline, subject, cfg_assist=cfg.assist)
        for case in prepared.cases:
            for per_side in case.interrupts:
                assert all(len(ticks) == 0 for ticks in per_side), per_side


@pytest.mark.parametrize(
    ("events", "says"),
    [
        ('[[events]]\nat_s = 5\nkind = "walk"\n', "but the patient is walking"),
        ('[[events]]\nat_s = 5\nkind = "speed"\nspeed_mps = 1.3\n', "outside RA slow's range"),
    ],
)
def test_a_protocol_with_a_bad_event_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], events: str, says: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text((PROTOCOLS / "paper.toml").read_text() + "\n" + events)
    assert main(["evaluate", "--protocol", str(path), "--quiet", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err
