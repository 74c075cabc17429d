"""The visit side of the clinic service against a real database and a fake runtime.

No processes: ``running_trial`` is a callable the test sets, recordings are small real
MCAP files written with the project's recorder.
"""

from __future__ import annotations

import html
import json
import re
import stat
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.clinic.recordings import RecordingStore
from app.clinic.visits import Visits, foxglove_layout
from app.db import crud
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.settings import prepare_data_dir, secure_sqlite_file
from controller.core.messages import TrialState
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.recording.recorder import Recorder, part_path, trial_metadata


@dataclass
class FakeRuntime:
    running: int | None = None
    calls: list[str] = field(default_factory=list)

    def running_trial(self) -> int | None:
        return self.running


def _reference(task: str, speed: float, phase: np.ndarray) -> np.ndarray:
    return np.full(len(phase), 1.0)


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    data = tmp_path / "data"
    prepare_data_dir(data)
    return data


@pytest.fixture
def factory(data_dir: Path) -> Iterator[sessionmaker[Session]]:
    url = f"sqlite:///{data_dir / 'hipexo.db'}"
    secure_sqlite_file(url)
    upgrade(url)
    engine = make_engine(url)
    yield make_session_factory(engine)
    engine.dispose()


@pytest.fixture
def runtime() -> FakeRuntime:
    return FakeRuntime()


@pytest.fixture
def visits(factory: sessionmaker[Session], data_dir: Path, runtime: FakeRuntime) -> Visits:
    store = RecordingStore(data_dir / "recordings")
    return Visits(factory, store, runtime.running_trial, data_dir / "exports", _reference)


def _record(path: Path, trial_id: int, seconds: float = 2.0) -> None:
    meta = trial_metadata(subject_code="S1", session_id=1, trial_id=trial_id, config="{}")
    rec = Recorder(path, meta, fsync=False).start()
    t0 = rec.now_ns()
    for k in range(int(seconds * 100)):
        ns = t0 + k * 10_000_000
        phase = (k % 100) * 1.0
        rec.record("/torque/command", {"left_nm": 2.0, "right_nm": 0.0}, ns)
        rec.record("/phase/estimate", {"left_pct": phase, "right_pct": phase}, ns)
        rec.record("/sim/truth", {"left_phase_pct": phase, "right_phase_pct": phase}, ns)
        if k % 100 == 0:
            for side in ("left", "right"):
                rec.record("/gait/events", {"side": side, "kind": "heel_strike"}, ns)
        if k % 50 == 25:
            rec.record(
                "/adaptation/update",
                {"side": "left", "latency_ms": 1400.0 + k, "bins": 1, "replayed": []},
                ns,
            )
    rec.close()


def _trial(
    factory: sessionmaker[Session],
    store: RecordingStore,
    session_id: int,
    state: TrialState = TrialState.COMPLETED,
    summary: dict[str, object] | None = None,
    record: bool = True,
    assist: bool = True,
    fault: str | None = None,
) -> int:
    with factory() as db:
        spec = TrialSpec(Task.LG, 1.0, assist=assist, heel_strikes=HeelStrikeSource.FORCE_PLATE)
        t = crud.create_trial(db=db, session_id=session_id, spec=spec)
        db.commit()
        trial_id = t.id
    if record:
        _record(store.path_for(trial_id), trial_id)
    if state.final:
        with factory() as db:
            crud.finish_trial(
                db=db, trial_id=trial_id, state=state.value, summary=summary, fault=fault
            )
            rec = store.finish(trial_id)
            if rec is not None:
                crud.add_recording(
                    db=db, trial_id=trial_id, path=rec.relative, size_bytes=rec.size_bytes,
                    sha256=rec.sha256,
                )  # fmt: skip
            db.commit()
    return trial_id


# --- subjects -----------------------------------------------------------------------------
def test_empty_and_invalid_codes_are_refused_with_a_sentence_about_the_code(
    visits: Visits,
) -> None:
    with pytest.raises(crud.InvalidInput) as err:
        visits.subject_by_code("   ", create=True)
    assert err.value.field == "code" and "subject's pseudonymous code" in err.value.message
    with pytest.raises(crud.InvalidInput) as err:
        visits.subject_by_code("Jane Doe!", create=True)
    assert err.value.field == "code"
    assert "'Jane Doe!' is not a valid subject code" in err.value.message
    with pytest.raises(crud.NotFound):
        visits.subject_by_code("S1")
    made = visits.subject_by_code(" S1 ", create=True)
    assert made["created"] is True
    assert visits.subject_by_code("S1") == {**made, "created": False}


# --- visits -------------------------------------------------------------------------------
def test_one_patient_one_code_whatever_its_case_or_width(visits: Visits) -> None:
    made = visits.subject_by_code("S1", create=True)
    for twin in ("s1", "\uff33\uff11"):  # s1, Ｓ１
        with pytest.raises(crud.Conflict, match="'S1' already exists") as err:
            visits.subject_by_code(twin, create=True)
        assert err.value.field == "code"
        with pytest.raises(crud.Conflict, match="'S1' already exists"):
            visits.subject_by_code(twin)
    assert visits.subject_by_code("S1") == {**made, "created": False}
    with visits.sessions() as db:
        assert [s.code for s in crud.list_subjects(db=db)] == ["S1"]


def test_close_is_refused_while_a_trial_of_the_visit_runs(
    visits: Visits, factory: sessionmaker[Session], runtime: FakeRuntime
) -> None:
    subject = visits.subject_by_code("S1", create=True)
    sess = visits.start_session(subject["id"])
    runtime.running = _trial(factory, visits.store, sess["id"], TrialState.RUNNING, record=False)
    with pytest.raises(crud.Conflict, match="still running: stop it before closing the visit"):
        visits.close_session(sess["id"])
    runtime.running = None
    closed = visits.close_session(sess["id"])
    assert closed["closed_at"] is not None
    with pytest.raises(crud.Conflict, match="already closed"):
        visits.close_session(sess["id"])


def test_export_holds_finished_recordings_session_json_and_a_layout(
    visits: Visits, factory: sessionmaker[Session], data_dir: Path
) -> None:
    subject = visits.subject_by_code("S1", create=True)
    sess = visits.start_session(subject["id"])
    ids = [_trial(factory, visits.store, sess["id"], assist=a) for a in (False, True)]
    # Bring-up: the zero (stored with the visit) and two direction checks (audit log).
    with factory() as db:
        crud.set_session_zero(db=db, session_id=sess["id"], left_deg=3.5, right_deg=-2.0)
        for side, agrees in (("left", True), ("right", False)):
            detail = {"side": side, "agrees": agrees, "motion_deg": 1.2 if agrees else -0.8}
            crud.audit(db=db, action="direction_check", session_id=sess["id"], detail=detail)
        db.commit()
    bringup = visits.history(subject["id"])[0].bringup
    assert bringup.zeroed and (bringup.zero_left_deg, bringup.zero_right_deg) == (3.5, -2.0)
    assert [(c["side"], c["agrees"]) for c in bringup.direction_checks] == [
        ("left", True),
        ("right", False),
    ]
    export = visits.export_session(sess["id"])
    assert export.filename == "S1_visit01.zip"
    assert stat.S_IMODE(export.path.stat().st_mode) == 0o600
    assert stat.S_IMODE(export.path.parent.stat().st_mode) == 0o700
    with zipfile.ZipFile(export.path) as zf:
        meta = json.loads(zf.read("session.json"))
        assert [t["id"] for t in meta["trials"]] == ids
        assert meta["foxglove_layout"] == "foxglove-layout.json"
        assert [t["kind"] for t in meta["trials"]] == ["transparent", "assisted"]
        assert meta["visit_number"] == 1
        assert meta["bringup"]["zero"]["left_deg"] == 3.5
        checks = meta["bringup"]["direction_checks"]
        assert [(c["side"], c["agrees"], c["motion_deg"]) for c in checks] == [
            ("left", True, 1.2),
            ("right", False, -0.8),
        ]
        layout = json.loads(zf.read("foxglove-layout.json"))
        assert layout == foxglove_layout()
        for t in meta["trials"]:
            # Named for the clinic: subject code, visit, History's trial number.
            assert t["recording_file"] == f"recordings/S1_visit01_trial{t['id']:02d}.mcap"
            assert zf.read(t["recording_file"])[-8:] == b"\x89MCAP0\r\n"  # finished: footer magic
        # The visit report rides along, as PDF and as HTML.
        assert meta["report_pdf"] == "S1_visit01_report.pdf"
        assert zf.read(meta["report_pdf"]).startswith(b"%PDF-")
        assert "Visit report: S1, visit 1" in zf.read(meta["report_html"]).decode()
    path, name = visits.recording_download(ids[1])
    assert name == f"S1_visit01_trial{ids[1]:02d}.mcap" and path == visits.store.path_for(ids[1])


def test_export_is_refused_while_its_trial_records(
    visits: Visits, factory: sessionmaker[Session], runtime: FakeRuntime
) -> None:
    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    runtime.running = _trial(factory, visits.store, sess["id"], TrialState.RUNNING, record=False)
    with pytest.raises(crud.Conflict, match="still recording: stop it, then export"):
        visits.export_session(sess["id"])


def test_every_plot_path_of_the_layout_names_a_recorded_topic() -> None:
    from controller.recording.recorder import TOPICS

    for panel in foxglove_layout()["configById"].values():
        for p in panel.get("paths", []):
            topic, _, key = p["value"].partition(".")
            assert topic in TOPICS and key in TOPICS[topic].schema["properties"], p


# --- history, progress, review -------------------------------------------------------------
def test_history_lists_visits_with_their_trials_and_tracking_errors(
    visits: Visits, factory: sessionmaker[Session]
) -> None:
    subject = visits.subject_by_code("S1", create=True)
    first = visits.start_session(subject["id"])
    summary = {
        "adaptation": {"updates": 7},
        "phase_vs_truth": {"late_rmse_pct": 3.25},
        "label_phase_rmse_pct": 2.5,
        "loop": {"ticks": 1234},
    }
    a = _trial(factory, visits.store, first["id"], summary=summary)
    b = _trial(factory, visits.store, first["id"], TrialState.ABORTED)
    visits.close_session(first["id"])
    second = visits.start_session(subject["id"])
    hist = visits.history(subject["id"])
    assert [v.id for v in hist] == [first["id"], second["id"]]
    assert hist[0].closed_at is not None and hist[1].trials == ()
    ta, tb = hist[0].trials
    assert (ta.id, ta.state, ta.updates, ta.phase_rmse_pct) == (a, TrialState.COMPLETED, 7, 3.25)
    assert tb.id == b and tb.state is TrialState.ABORTED and tb.updates is None
    # commanded 2 N·m on the left, 0 on the right, against a 1 N·m reference: RMSE 1 each.
    assert ta.torque_rmse_nm == pytest.approx(1.0)
    assert ta.recording_id is not None and ta.duration_s == 12.3  # walking time: ticks
    assert tb.duration_s is not None  # no loop summary: from its timestamps
    # Kinds beside states; the real-device measures: labels, bins, torque at the labels.
    assert (ta.kind, tb.kind) == ("assisted", "assisted")
    assert ta.label_phase_rmse_pct == 2.5
    # commanded 2 N·m left, 0 right against the 1 N·m profile at the labelled phase
    assert ta.torque_label_rmse_nm == pytest.approx(1.0)
    c = _trial(factory, visits.store, second["id"], summary=summary, assist=False)
    prog = visits.progress(subject["id"])
    # Progress plots completed assisted trials; the aborted and the transparent are listed.
    assert prog.trial_ids == (a,) and prog.phase_rmse_pct == (3.25,)
    assert prog.label_phase_rmse_pct == (2.5,) and prog.updates == (7.0,)
    assert prog.left_out == ((b, "aborted"), (c, "transparent"))
    assert prog.visit_numbers == (1,)
    tc = visits.history(subject["id"])[1].trials[0]
    assert tc.kind == "transparent" and tc.torque_label_rmse_nm is None  # no torque to track
    # Visits are numbered per subject: another subject's first visit is its visit 1.
    other = visits.start_session(visits.subject_by_code("S2", create=True)["id"])
    assert other["number"] == 1 and [v.number for v in hist] == [1, 2]


def test_one_open_visit_per_subject(visits: Visits) -> None:
    subject = visits.subject_by_code("S1", create=True)
    first = visits.start_session(subject["id"])
    assert first["number"] == 1 and not first["resumed_open"]
    again = visits.start_session(subject["id"], resume=False)
    assert again["id"] == first["id"] and again["resumed_open"]  # handed back, not a new one
    assert len(visits.history(subject["id"])) == 1
    visits.close_session(first["id"])
    second = visits.start_session(subject["id"])
    assert second["id"] != first["id"] and second["number"] == 2
    assert visits.visit_number(second["id"]) == 2


def test_review_reads_the_recording(visits: Visits, factory: sessionmaker[Session]) -> None:
    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    trial_id = _trial(factory, visits.store, sess["id"])
    r = visits.review(trial_id)
    assert len(r.t_s) == 200 and r.t_s[0] == 0.0 and r.t_s[-1] == pytest.approx(1.99)
    assert np.all(r.torque_nm["left"] == 2.0) and np.all(r.reference_nm["left"] == 1.0)
    assert r.torque_rmse_nm == {"left": pytest.approx(1.0), "right": pytest.approx(1.0)}
    assert np.allclose(r.phase_pct["left"][:100], np.arange(100.0))
    assert [round(u[2]) for u in r.updates] == [1425, 1475, 1525, 1575]


def test_review_refusals(
    visits: Visits, factory: sessionmaker[Session], runtime: FakeRuntime
) -> None:
    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    running = _trial(factory, visits.store, sess["id"], TrialState.RUNNING, record=False)
    with pytest.raises(crud.Conflict, match="still running: review it once it has ended"):
        visits.review(running)
    norec = _trial(factory, visits.store, sess["id"], TrialState.FAULTED, record=False)
    with pytest.raises(crud.NotFound, match="has no recording"):
        visits.review(norec)
    with pytest.raises(crud.NotFound):
        visits.review(9999)


# --- recovery and the recording store -----------------------------------------------------
def test_recovery_aborts_left_running_trials_and_recovers_their_part_file(
    visits: Visits, factory: sessionmaker[Session]
) -> None:
    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    trial_id = _trial(factory, visits.store, sess["id"], TrialState.RUNNING, record=False)
    out = visits.store.path_for(trial_id)
    _record(out, trial_id)
    out.rename(part_path(out))  # as a dead recorder leaves it
    assert visits.recover_interrupted() == [trial_id]
    with factory() as db:
        t = crud.get_trial(db=db, trial_id=trial_id)
        assert t.state == TrialState.ABORTED and "server stopped" in (t.fault or "")
        rec = crud.recording_for_trial(db=db, trial_id=trial_id)
        assert rec is not None and rec.path == out.name
    assert out.exists() and not part_path(out).exists()
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert visits.recover_interrupted() == []


def test_store_never_resolves_outside_its_folder(visits: Visits, data_dir: Path) -> None:
    (data_dir / "secret.txt").write_text("x")
    with pytest.raises(crud.NotFound):
        visits.store.resolve("../secret.txt")
    with pytest.raises(crud.InvalidInput):
        visits.store.path_for(0)


# --- owner-only data ----------------------------------------------------------------------
def test_data_dir_database_and_recordings_are_owner_only(tmp_path: Path) -> None:
    from app.settings import Settings

    data = tmp_path / "new-data"
    settings = Settings.build(data_dir=data, database_url=None)
    upgrade(settings.database_url)
    assert stat.S_IMODE(data.stat().st_mode) == 0o700
    assert stat.S_IMODE((data / "recordings").stat().st_mode) == 0o700
    for f in data.rglob("*"):
        mode = stat.S_IMODE(f.stat().st_mode)
        assert mode & 0o077 == 0, (f, oct(mode))
    assert stat.S_IMODE((data / "hipexo.db").stat().st_mode) == 0o600


def test_a_damaged_recording_is_a_sentence_not_an_error(
    visits: Visits, factory: sessionmaker[Session]
) -> None:
    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    trial_id = _trial(factory, visits.store, sess["id"])
    path = visits.store.path_for(trial_id)
    path.write_bytes(path.read_bytes()[:200])  # cut: no footer, no summary
    with pytest.raises(crud.Conflict, match="is damaged and cannot be reviewed"):
        visits.review(trial_id)
    (visit,) = visits.history(sess["subject_id"])
    assert visit.trials[0].torque_rmse_nm is None


def test_an_outcome_kept_early_survives_a_server_killed_before_the_stop_answered(
    visits: Visits, factory: sessionmaker[Session]
) -> None:
    """The sidecar written the moment the controller reported the end (before the final
    snapshot and the recording's checksum): a server killed then, the next start stores
    the trial as it ended, with its recording and the latest periodic snapshot (before:
    ``aborted``, "the server stopped", personalization lost)."""
    from app.clinic.outcomes import OutcomeStore
    from controller.adaptation.adapter import SideAdapter
    from controller.core.config import load_config

    sess = visits.start_session(visits.subject_by_code("S1", create=True)["id"])
    tid = _trial(factory, visits.store, sess["id"], state=TrialState.RUNNING)
    cfg = load_config().adaptation
    blob = SideAdapter(cfg, np.zeros((2, 80)), np.zeros(2), "manifold_replay", 0).snapshot()
    OutcomeStore(factory, visits.store).keep_early(
        trial_id=tid,
        state=TrialState.COMPLETED,
        fault=None,
        summary={"loop": {"ticks": 200}},
        snapshots=(blob, blob),
    )
    # The server is killed here; the next one starts.
    assert visits.recover_interrupted(OutcomeStore(factory, visits.store)) == [tid]
    with factory() as db:
        trial = crud.get_trial(db=db, trial_id=tid)
        assert trial.state == TrialState.COMPLETED.value and trial.fault is None
        assert trial.summary["loop"] == {"ticks": 200} and trial.summary["kept_early"]
        rec = crud.recording_for_trial(db=db, trial_id=tid)
        assert rec is not None and visits.store.resolve(rec.path).exists()
        snap = crud.latest_snapshot(db=db, subject_id=sess["subject_id"])
        assert snap is not None and snap.trial_id == tid


# --- the visit report ----------------------------------------------------------------------
def _pdf_text(pdf: bytes) -> tuple[int, str, str]:
    """Page count, all text (whitespace collapsed) and the last page's text of a PDF."""
    import io

    from pypdf import PdfReader

    pages = PdfReader(io.BytesIO(pdf)).pages
    texts = [" ".join(p.extract_text().split()) for p in pages]
    return len(pages), " ".join(texts), texts[-1]


def test_the_visit_report_says_what_the_database_holds(
    visits: Visits, factory: sessionmaker[Session]
) -> None:
    from app.clinic.report import config_hash
    from controller.core.config import load_config
    from controller.recording.recorder import installed_version

    cfg = load_config()
    visits.config = cfg
    subject = visits.subject_by_code("HEMI-007", create=True)
    first = visits.start_session(subject["id"])
    earlier = _trial(factory, visits.store, first["id"], summary={"label_phase_rmse_pct": 9.0})
    visits.close_session(first["id"])
    sess = visits.start_session(subject["id"])
    with factory() as db:
        crud.set_session_zero(db=db, session_id=sess["id"], left_deg=3.5, right_deg=-2.0)
        for side, agrees in (("left", True), ("right", False)):
            detail = {"side": side, "agrees": agrees, "motion_deg": 1.2 if agrees else -0.8}
            crud.audit(db=db, action="direction_check", session_id=sess["id"], detail=detail)
        db.commit()
    tripped = {
        "adaptation": {"updates": 7},
        "label_phase_rmse_pct": 4.25,
        "loop": {"ticks": 6010},
        "device": {"summary": {"watchdog_timeouts_by_side": {"left": 2, "right": 1}}},
    }
    done = _trial(factory, visits.store, sess["id"], summary=tripped)
    quiet = _trial(factory, visits.store, sess["id"], assist=False)
    stopped = _trial(factory, visits.store, sess["id"], TrialState.ABORTED, fault="E-STOP pressed")
    visits.close_session(sess["id"])
    pdf, html_text, filename = visits.visit_report(sess["id"])
    assert filename == "HEMI-007_visit02_report.pdf"
    pages, text, last = _pdf_text(pdf)
    assert 1 <= pages <= 3  # a short visit is a page or two, not an empty or runaway file
    row = visits.history(subject["id"])[1]
    assert row.number == 2 and row.closed_at is not None
    facts = [
        "Visit report: HEMI-007, visit 2",
        f"started {row.started_at} UTC",
        f"closed {row.closed_at} UTC",
        # the bring-up, with real minus signs
        "Zero: left 3.5°, right \u22122.0°",
        "DOES NOT AGREE",
        "\u22120.8°",
        # who acted: the audit log of the visit and its trials
        "direction check",
        "session close",
        # every trial: kind, state, faults (each motor named), updates, label-based error
        f"{done} assisted LG 1 m/s 60.1 completed "
        "motor watchdog trips: left motor 2, right motor 1 7 4.2",
        f"{quiet} transparent LG",
        "E-STOP pressed",
        "aborted",
        f"hipexo {installed_version()}",
        f"configuration hash {config_hash(cfg)}",
        "Signature: ____",
    ]
    shown = " ".join(html.unescape(re.sub(r"<[^>]+>", " ", html_text)).split())
    for fact in facts:
        assert fact in text, fact
        assert fact in shown, fact
    assert "Signature" in last  # the line to sign ends the document
    # This visit's trials only: the earlier visit's trial is in the progress figure, not here.
    trials = text.split("Who acted", 1)[1].split("Trials", 1)[1].split("Progress", 1)[0]
    assert f" {stopped} assisted LG" in trials and f" {earlier} assisted" not in trials
    # the progress figure, in both
    assert pdf.count(b"/Subtype /Image") >= 1
    assert '<img alt="Completed assisted trials' in html_text
    with pytest.raises(crud.NotFound):
        visits.visit_report(9999)
