"""A bounded snapshot history: the visit keeps its newest snapshot and what a clinician
can resume from; pruning never breaks a resume; a database made before snapshot format 2
still resumes; ``hipexo bench --only storage``. A real SQLite file throughout."""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from app.bench_storage import _year, bench_storage, synthetic_adapters
from app.cli import main
from app.clinic.outcomes import Outcome, OutcomeStore
from app.clinic.recordings import RecordingStore
from app.db import crud
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Snapshot, Trial
from controller.adaptation.adapter import _HEADER, SNAPSHOT_MAGIC, SideAdapter
from controller.core.config import load_config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task

SPEC = TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)


@pytest.fixture
def clinic(tmp_path: Path) -> tuple[object, OutcomeStore]:
    url = f"sqlite:///{tmp_path / 'hipexo.db'}"
    upgrade(url)
    sessions = make_session_factory(make_engine(url))
    return sessions, OutcomeStore(sessions, RecordingStore(tmp_path / "recordings"))


def _finish(
    sessions: object, outcomes: OutcomeStore, visit: int, blobs: tuple[bytes, bytes]
) -> int:
    with sessions() as db:  # type: ignore[operator]
        trial_id = crud.create_trial(db=db, session_id=visit, spec=SPEC).id
        db.commit()
    outcome = Outcome(trial_id, "completed", None, {}, "", None, blobs, (3, 3))
    assert outcomes.apply(outcome)
    return int(trial_id)


def _first_visit(sessions: object, code: str) -> tuple[int, int]:
    with sessions() as db:  # type: ignore[operator]
        subject = crud.create_subject(db=db, code=code).id
        visit = crud.create_session(db=db, subject_id=subject).id
        db.commit()
    return int(subject), int(visit)


def _blobs(n: int) -> tuple[bytes, bytes]:
    cfg = load_config()
    return tuple(a.snapshot() for a in synthetic_adapters(cfg, "manifold_ridge", 3, seed=n))  # type: ignore[return-value]


def test_a_visit_keeps_its_newest_snapshot_and_what_a_visit_resumed_from(clinic) -> None:  # type: ignore[no-untyped-def]
    sessions, outcomes = clinic
    subject, first = _first_visit(sessions, "P01")
    trials = [_finish(sessions, outcomes, first, _blobs(i)) for i in range(3)]
    with sessions() as db:
        kept = list(db.scalars(select(Snapshot)))
        assert [s.trial_id for s in kept] == [trials[-1]]
        # The pruned trials keep their bin count for the visit's history.
        assert db.get(Trial, trials[0]).summary["replay_bins"] == [3, 3]
        crud.close_session(db=db, session_id=first)
        resumed_from = crud.latest_snapshot(db=db, subject_id=subject)
        second = crud.create_session(
            db=db, subject_id=subject, restored_snapshot_id=resumed_from.id
        ).id
        db.commit()
    newest = _blobs(9)
    for i in range(2):
        _finish(sessions, outcomes, second, _blobs(10 + i))
    _finish(sessions, outcomes, second, newest)
    with sessions() as db:
        ids = {s.id: s.session_id for s in db.scalars(select(Snapshot))}
        # visit 1's last (visit 2 resumed from it) and visit 2's newest: nothing else.
        assert sorted(ids.values()) == [first, second] and resumed_from.id in ids
        latest = crud.latest_snapshot(db=db, subject_id=subject)
        assert crud.snapshot_blobs(latest) == list(newest)
    restored = [SideAdapter.restore(load_config().adaptation, b) for b in newest]
    assert [len(a.bins) for a in restored] == [3, 3]


def test_a_snapshot_a_visit_resumed_from_is_never_pruned(clinic) -> None:  # type: ignore[no-untyped-def]
    sessions, outcomes = clinic
    subject, visit = _first_visit(sessions, "P02")
    _finish(sessions, outcomes, visit, _blobs(0))
    with sessions() as db:
        early = crud.latest_snapshot(db=db, subject_id=subject).id
        # e.g. a second device's visit opened while this one still ran trials
        crud.create_session(db=db, subject_id=subject, restored_snapshot_id=early)
        db.commit()
    _finish(sessions, outcomes, visit, _blobs(1))
    _finish(sessions, outcomes, visit, _blobs(2))
    with sessions() as db:
        assert early in {s.id for s in db.scalars(select(Snapshot))}
        assert len(list(db.scalars(select(Snapshot)))) == 2


def _version_1(blob: bytes) -> bytes:
    """The same adapter in the format before version 2 (uncompressed, float64 features
    where it has them)."""
    payload = blob[_HEADER.size :]
    with np.load(io.BytesIO(payload)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays = {k: v.astype(np.float64) if k.endswith("_f") else v for k, v in arrays.items()}
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    data = buf.getvalue()
    return _HEADER.pack(SNAPSHOT_MAGIC, 1, hashlib.sha256(data).digest(), len(data)) + data


def test_a_database_made_before_format_2_still_resumes(clinic) -> None:  # type: ignore[no-untyped-def]
    sessions, outcomes = clinic
    cfg = load_config()
    old = [_version_1(a.snapshot()) for a in synthetic_adapters(cfg, "manifold_replay", 3)]
    with sessions() as db:
        subject = crud.create_subject(db=db, code="P03").id
        visit = crud.create_session(db=db, subject_id=subject).id
        trial = crud.create_trial(db=db, session_id=visit, spec=SPEC).id
        crud.add_snapshot(
            db=db, subject_id=subject, session_id=visit, trial_id=trial, blobs=old,
            format_version=1, bins_left=3, bins_right=3,
        )  # fmt: skip
        crud.finish_trial(db=db, trial_id=trial, state="completed", summary={}, fault=None)
        crud.close_session(db=db, session_id=visit)
        db.commit()
    with sessions() as db:  # the next visit resumes from it, as the clinic does
        snap = crud.latest_snapshot(db=db, subject_id=subject)
        nxt = crud.create_session(db=db, subject_id=subject, restored_snapshot_id=snap.id).id
        blobs = crud.snapshot_blobs(snap)
        db.commit()
    adapters = [SideAdapter.restore(cfg.adaptation, b) for b in blobs]
    assert [len(a.bins) for a in adapters] == [3, 3]
    assert adapters[0].bins[next(iter(adapters[0].bins))].sample.features.dtype == np.float64
    new = (adapters[0].snapshot(), adapters[1].snapshot())
    assert all(len(n) < len(o) for n, o in zip(new, old, strict=True))
    _finish(sessions, outcomes, nxt, new)
    with sessions() as db:
        assert len(list(db.scalars(select(Snapshot)))) == 2  # the old one: resumed from


def test_a_year_stays_bounded_and_resumes(tmp_path: Path) -> None:
    cfg = load_config()
    year = _year(cfg, "manifold_ridge", bins=4, visits=3, trials=3, root=tmp_path)
    assert year["visits"] == 3 and year["resume_ms"] is not None
    assert 0 < year["snapshot_bytes_per_bin"] <= 15_000
    # Pruned: about one snapshot per visit, not one per trial.
    assert year["year_db_mb"] < year["year_db_mb_every_trial_kept"] * 3 / 9 + 0.5
    with make_session_factory(make_engine(f"sqlite:///{tmp_path / 'year.db'}"))() as db:
        assert len(list(db.scalars(select(Snapshot)))) == 3


def test_bench_only_storage_writes_its_section(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.bench_storage as bs

    small = bs.bench_storage
    monkeypatch.setattr(bs, "bench_storage", lambda cfg: small(cfg, bins=6, visits=2, trials=2))
    (tmp_path / "bench.json").write_text(json.dumps({"loop": {"misses": 0}}))
    assert main(["bench", "--only", "storage", "--out", str(tmp_path)]) == 0
    got = json.loads((tmp_path / "bench.json").read_text())
    assert got["loop"] == {"misses": 0}  # the other sections stay
    s = got["storage"]
    for key in (
        "snapshot_bytes_per_bin",
        "trial_snapshot_kb",
        "visit_db_mb",
        "year_db_mb",
        "resume_ms",
    ):
        assert s[key] is not None and s[key] > 0
    assert set(s["methods"]) == {"manifold_replay", "manifold_ridge"}
    assert s["methods"]["manifold_ridge"]["snapshot_bytes_per_bin"] <= 15_000


def test_storage_section_puts_the_configured_method_on_top() -> None:
    cfg = load_config()
    cfg = replace(cfg, adaptation=replace(cfg.adaptation, method="manifold_ridge"))
    s = bench_storage(cfg, bins=2, visits=1, trials=2, methods=("manifold_ridge",))
    assert (
        s["method"] == "manifold_ridge"
        and s["year_db_mb"] == s["methods"]["manifold_ridge"]["year_db_mb"]
    )
