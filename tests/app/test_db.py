"""Database layer: migrations, SQLite pragmas, data functions and their rules, persistence.

Every test runs against a real SQLite file, and again against PostgreSQL when
``HIPEXO_TEST_POSTGRES_URL`` names a server (``.ci/postgres.sh`` prints one); each PostgreSQL
test gets its own throw-away database, created through that URL and dropped afterwards.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from collections.abc import Iterator
from datetime import UTC, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, create_engine, inspect, text, update
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session as OrmSession

from app.db import crud
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import current, head, upgrade
from app.db.models import Base, Snapshot, Trial
from controller.core.config import ClinicConfig
from controller.core.spec import TrialSpec, TrialSpecError
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from tests.app.conftest import drop_database

POSTGRES_URL = os.environ.get("HIPEXO_TEST_POSTGRES_URL")
BACKENDS = ["sqlite"] + (["postgres"] if POSTGRES_URL else [])
TABLES = {
    "subjects",
    "sessions",
    "trials",
    "recordings",
    "snapshots",
    "audit_log",
    "heel_strike_calibrations",
}


@pytest.fixture(params=BACKENDS)
def blank_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of an empty, never-migrated database."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'hipexo.db'}"
        return
    assert POSTGRES_URL is not None
    admin_url = make_url(POSTGRES_URL)
    name = f"hipexo_t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        yield admin_url.set(database=name).render_as_string(hide_password=False)
        drop_database(admin, name)
    finally:
        admin.dispose()


@pytest.fixture
def db_url(blank_url: str) -> str:
    """The URL of a database migrated to the newest revision."""
    upgrade(blank_url)
    return blank_url


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def db(engine: Engine) -> Iterator[OrmSession]:
    with make_session_factory(engine)() as session:
        yield session


def _visit(db: OrmSession, code: str = "S01") -> tuple[int, int]:
    subject = crud.create_subject(db=db, code=code)
    session = crud.create_session(db=db, subject_id=subject.id)
    return subject.id, session.id


def _trial(db: OrmSession, session_id: int, task: str = "LG") -> Trial:
    spec = TrialSpec(Task(task), 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)
    return crud.create_trial(db=db, session_id=session_id, spec=spec)


# --------------------------------------------------------------------------- migrations


def test_upgrade_creates_every_table_and_twice_is_a_no_op(blank_url: str) -> None:
    assert current(blank_url) is None
    upgrade(blank_url)
    assert current(blank_url) == head() is not None
    upgrade(blank_url)
    assert current(blank_url) == head()
    eng = make_engine(blank_url)
    try:
        assert TABLES | {"alembic_version"} == set(inspect(eng).get_table_names())
        with eng.connect() as conn:
            # The hand-written migration and the models describe the same schema.
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
        indexed = {t: {i["name"] for i in inspect(eng).get_indexes(t)} for t in TABLES}
        assert "ix_sessions_subject_id" in indexed["sessions"]
        assert {"ix_snapshots_subject_id", "ix_snapshots_created_at"} <= indexed["snapshots"]
        assert "ix_trials_session_id" in indexed["trials"]
    finally:
        eng.dispose()


def test_sqlite_connections_use_wal_foreign_keys_and_busy_timeout(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'wal.db'}"
    upgrade(url)
    eng = make_engine(url)
    try:
        with eng.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert (conn.exec_driver_sql("PRAGMA busy_timeout").scalar() or 0) >= 1000
    finally:
        eng.dispose()
    assert (tmp_path / "wal.db").exists()


def test_foreign_keys_and_state_check_are_enforced(db: OrmSession) -> None:
    db.add(Trial(session_id=999, task="LG", speed_mps=1, incline_deg=0, adapt=True, replay=True))
    with pytest.raises(IntegrityError):
        db.flush()
    db.rollback()
    _, session_id = _visit(db)
    trial = _trial(db, session_id)
    db.commit()
    with pytest.raises(IntegrityError):
        db.execute(update(Trial).where(Trial.id == trial.id).values(state="paused"))
        db.flush()
    db.rollback()


# --------------------------------------------------------------------------- subjects


@pytest.mark.parametrize(
    "code", ["", "x" * 33, "Jane Doe", "Jöhn", "a/b", "a.b", " S01", "S01\n", None, 12]
)
def test_invalid_subject_codes_are_rejected(db: OrmSession, code: object) -> None:
    with pytest.raises(crud.InvalidInput) as err:
        crud.create_subject(db=db, code=code)  # type: ignore[arg-type]
    assert err.value.field == "code"
    assert "code" in str(err.value)


def test_subjects_are_unique_and_found(db: OrmSession) -> None:
    a = crud.create_subject(db=db, code="S-01_a")
    b = crud.create_subject(db=db, code="x" * 32)
    db.commit()
    assert a.id is not None and a.created_at.tzinfo is not None
    with pytest.raises(crud.Conflict) as err:
        crud.create_subject(db=db, code="S-01_a")
    assert err.value.field == "code"
    assert crud.get_subject(db=db, subject_id=a.id).code == "S-01_a"
    assert crud.get_subject_by_code(db=db, code="x" * 32) is b
    assert crud.get_subject_by_code(db=db, code="nobody") is None
    assert [s.code for s in crud.list_subjects(db=db)] == ["S-01_a", "x" * 32]
    with pytest.raises(crud.NotFound):
        crud.get_subject(db=db, subject_id=12345)


# --------------------------------------------------------------------------- life cycle


def test_session_life_cycle(db: OrmSession) -> None:
    with pytest.raises(crud.NotFound):
        crud.create_session(db=db, subject_id=42)
    subject_id, session_id = _visit(db)
    db.commit()
    session = crud.get_session(db=db, session_id=session_id)
    assert session.subject_id == subject_id
    assert session.restored_bins == 0 and session.restored_snapshot_id is None
    assert session.closed_at is None
    closed = crud.close_session(db=db, session_id=session_id)
    db.commit()
    assert closed.closed_at is not None and closed.closed_at >= closed.started_at
    with pytest.raises(crud.Conflict):
        crud.close_session(db=db, session_id=session_id)
    with pytest.raises(crud.Conflict) as err:
        _trial(db, session_id)
    assert err.value.field == "session_id"
    with pytest.raises(crud.NotFound):
        crud.get_session(db=db, session_id=999)
    with pytest.raises(crud.InvalidInput):
        crud.create_session(db=db, subject_id=subject_id, restored_bins=-1)


def test_trial_life_cycle_and_state_rules(db: OrmSession) -> None:
    subject_id, s1 = _visit(db)
    t1 = _trial(db, s1, "LG")
    spec = TrialSpec(Task.RA, 0.8, 5.0, replay=False, heel_strikes=HeelStrikeSource.KINEMATIC)
    t2 = crud.create_trial(db=db, session_id=s1, spec=spec)
    db.commit()
    assert (t1.state, t1.heel_strikes, t1.ended_at) == ("running", "force-plate", None)
    assert (t2.task, t2.speed_mps, t2.incline_deg, t2.replay) == ("RA", 0.8, 5.0, False)
    assert [t.id for t in crud.running_trials(db=db)] == [t1.id, t2.id]

    summary = {"phase_rmse_pct": np.float64(7.5), "updates": np.int64(11), "torque": float("nan")}
    done = crud.finish_trial(db=db, trial_id=t1.id, state="completed", summary=summary)
    db.commit()
    assert done.state == "completed" and done.ended_at is not None
    with pytest.raises(crud.Conflict):
        crud.finish_trial(db=db, trial_id=t1.id, state="aborted")
    with pytest.raises(crud.InvalidInput) as err:
        crud.finish_trial(db=db, trial_id=t2.id, state="running")
    assert err.value.field == "state"
    crud.finish_trial(db=db, trial_id=t2.id, state="faulted", fault="controller died")
    db.commit()
    assert crud.running_trials(db=db) == []

    db.expire_all()  # read back from the database, not the identity map
    again = crud.get_trial(db=db, trial_id=t1.id)
    assert again.summary == {"phase_rmse_pct": 7.5, "updates": 11, "torque": None}
    assert crud.get_trial(db=db, trial_id=t2.id).fault == "controller died"

    crud.close_session(db=db, session_id=s1)
    s2 = crud.create_session(db=db, subject_id=subject_id).id
    t3 = _trial(db, s2, "RD")
    _, other = _visit(db, "S02")
    _trial(db, other)
    db.commit()
    assert [t.id for t in crud.trials_for_subject(db=db, subject_id=subject_id)] == [
        t1.id,
        t2.id,
        t3.id,
    ]
    assert [t.id for t in crud.trials_for_session(db=db, session_id=s2)] == [t3.id]
    with pytest.raises(crud.NotFound):
        crud.trials_for_subject(db=db, subject_id=999)
    with pytest.raises(crud.NotFound):
        crud.get_trial(db=db, trial_id=999)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("task", "XX"),
        ("speed_mps", -0.1),
        ("speed_mps", float("nan")),
        ("speed_mps", "fast"),
        ("incline_deg", float("inf")),
        ("adapt", "yes"),
        ("heel_strikes", "guess"),
    ],
)
def test_invalid_trial_input_names_the_field(field: str, value: object) -> None:
    """A trial is validated once, as a :class:`TrialSpec`, before anything is stored."""
    args: dict[str, Any] = {"task": "LG", "speed_mps": 1.0, "incline_deg": 0.0}
    args[field] = value
    with pytest.raises(TrialSpecError) as err:
        TrialSpec(**args).check(ClinicConfig())
    assert err.value.field == field
    assert str(value) in str(err.value) or field in str(err.value)


def test_a_trial_row_keeps_its_whole_spec(db: OrmSession) -> None:
    _, session_id = _visit(db)
    spec = TrialSpec(Task.RD, 0.6, 5.0, assist=False, heel_strikes=HeelStrikeSource.FOOTSWITCH)
    trial = crud.create_trial(db=db, session_id=session_id, spec=spec)
    db.commit()
    db.expire_all()
    stored = crud.get_trial(db=db, trial_id=trial.id)
    assert stored.spec == spec.record()
    assert TrialSpec(**{**stored.spec, "task": Task(stored.spec["task"])}) == spec


# --------------------------------------------------------------------------- files


def test_recording_round_trip(db: OrmSession) -> None:
    _, session_id = _visit(db)
    trial = _trial(db, session_id)
    digest = hashlib.sha256(b"mcap").hexdigest()
    rec = crud.add_recording(
        db=db, trial_id=trial.id, path="S01/trial_1.mcap", size_bytes=4, sha256=digest
    )
    db.commit()
    db.expire_all()
    got = crud.get_recording(db=db, recording_id=rec.id)
    assert (got.trial_id, got.path, got.size_bytes, got.sha256) == (
        trial.id,
        "S01/trial_1.mcap",
        4,
        digest,
    )
    assert crud.recording_for_trial(db=db, trial_id=trial.id) is got
    assert crud.recording_for_trial(db=db, trial_id=999) is None
    with pytest.raises(crud.Conflict):
        crud.add_recording(db=db, trial_id=trial.id, path="b.mcap", size_bytes=1, sha256=digest)
    other = _trial(db, session_id)
    for bad_path in ("../escape.mcap", "/etc/passwd", "C:\\x.mcap", ""):
        with pytest.raises(crud.InvalidInput) as err:
            crud.add_recording(db=db, trial_id=other.id, path=bad_path, size_bytes=1, sha256=digest)
        assert err.value.field == "path"
    with pytest.raises(crud.InvalidInput) as err:
        crud.add_recording(db=db, trial_id=other.id, path="a.mcap", size_bytes=1, sha256="00")
    assert err.value.field == "sha256"
    with pytest.raises(crud.NotFound):
        crud.get_recording(db=db, recording_id=999)


def _snap(n: int) -> bytes:
    """A real, valid adaptation snapshot, different for each n."""
    import numpy as np

    from controller.adaptation.adapter import SideAdapter
    from controller.core.config import AdaptationConfig

    rng = np.random.default_rng(n)
    return SideAdapter(AdaptationConfig(), rng.normal(size=(2, 8)), rng.normal(size=2)).snapshot()


def test_snapshot_round_trip_and_corruption(db: OrmSession) -> None:
    subject_id, session_id = _visit(db)
    trial = _trial(db, session_id)
    left, right = _snap(1), _snap(2)  # real adaptation snapshots: storage checks them
    snap = crud.add_snapshot(
        db=db, subject_id=subject_id, session_id=session_id, trial_id=trial.id,
        blobs=[left, right], format_version=1, bins_left=7, bins_right=0,
    )  # fmt: skip
    db.commit()
    db.expire_all()
    got = db.get(Snapshot, snap.id)
    assert got is not None
    assert crud.snapshot_blobs(got) == [left, right]
    assert (got.bins_left, got.bins_right, got.bins, got.format_version) == (7, 0, 7, 1)
    assert got.checksum == hashlib.sha256(got.data).hexdigest()

    # One flipped byte in storage must be caught before the blobs reach the runtime.
    corrupt = bytearray(got.data)
    corrupt[100] ^= 0xFF
    db.execute(update(Snapshot).where(Snapshot.id == snap.id).values(data=bytes(corrupt)))
    db.commit()
    db.expire_all()
    with pytest.raises(crud.InvalidInput, match="checksum"):
        crud.snapshot_blobs(crud.latest_snapshot(db=db, subject_id=subject_id))  # type: ignore[arg-type]

    packed = crud.pack_snapshot_blobs([b"ab", b"c"])
    assert crud.unpack_snapshot_blobs(packed) == [b"ab", b"c"]
    for broken in (b"", b"XXXX" + packed[4:], packed[:-1], packed + b"\0"):
        with pytest.raises(crud.InvalidInput):
            crud.unpack_snapshot_blobs(broken)

    with pytest.raises(crud.InvalidInput) as err:
        crud.add_snapshot(
            db=db, subject_id=subject_id, session_id=session_id, trial_id=None,
            blobs=[b"only one"], format_version=1, bins_left=0, bins_right=0,
        )  # fmt: skip
    assert err.value.field == "blobs"
    other_subject, _ = _visit(db, "S02")
    with pytest.raises(crud.InvalidInput) as err:
        crud.add_snapshot(
            db=db, subject_id=other_subject, session_id=session_id, trial_id=None,
            blobs=[b"", b""], format_version=1, bins_left=0, bins_right=0,
        )  # fmt: skip
    assert err.value.field == "session_id"


def test_latest_snapshot_picks_the_newest(db: OrmSession) -> None:
    subject_id, session_id = _visit(db)
    other_subject, other_session = _visit(db, "S02")
    assert crud.latest_snapshot(db=db, subject_id=subject_id) is None
    ids = []
    for n in range(3):
        snap = crud.add_snapshot(
            db=db, subject_id=subject_id, session_id=session_id, trial_id=None,
            blobs=[_snap(n), _snap(10 + n)], format_version=1, bins_left=n, bins_right=n + 1,
        )  # fmt: skip
        ids.append(snap.id)
    crud.add_snapshot(
        db=db, subject_id=other_subject, session_id=other_session, trial_id=None,
        blobs=[_snap(90), _snap(91)], format_version=1, bins_left=9, bins_right=9,
    )  # fmt: skip
    db.commit()
    latest = crud.latest_snapshot(db=db, subject_id=subject_id)
    assert latest is not None and latest.id == ids[-1]
    assert crud.snapshot_blobs(latest) == [_snap(2), _snap(12)]

    # Newest by sequence, not by wall clock: the clock stepped back an hour before the
    # last one was stored (its created_at is the oldest), and it still is the newest.
    db.execute(
        update(Snapshot)
        .where(Snapshot.id == ids[-1])
        .values(created_at=latest.created_at - timedelta(hours=1))
    )
    db.commit()
    db.expire_all()
    assert crud.latest_snapshot(db=db, subject_id=subject_id).id == ids[-1]  # type: ignore[union-attr]

    resumed = crud.create_session(
        db=db, subject_id=subject_id, restored_bins=latest.bins, restored_snapshot_id=latest.id
    )
    assert (resumed.restored_bins, resumed.restored_snapshot_id) == (5, latest.id)
    with pytest.raises(crud.InvalidInput):
        crud.create_session(db=db, subject_id=other_subject, restored_snapshot_id=latest.id)
    with pytest.raises(crud.NotFound):
        crud.create_session(db=db, subject_id=subject_id, restored_snapshot_id=999)


def test_audit_entries(db: OrmSession) -> None:
    subject_id, session_id = _visit(db)
    trial = _trial(db, session_id)
    crud.audit(db=db, action="session_start", subject_id=subject_id, session_id=session_id)
    crud.audit(db=db, action="trial_start", session_id=session_id, trial_id=trial.id)
    crud.audit(db=db, action="estop", trial_id=trial.id, detail={"torque_nm": np.float32(0)})
    db.commit()
    db.expire_all()
    log = crud.audit_log(db=db)
    assert [e.action for e in log] == ["estop", "trial_start", "session_start"]
    assert log[0].detail == {"torque_nm": 0.0} and log[0].at.tzinfo is not None
    assert log[2].subject_id == subject_id
    assert [e.action for e in crud.audit_log(db=db, limit=1)] == ["estop"]
    with pytest.raises(crud.InvalidInput) as err:
        crud.audit(db=db, action="Not An Action")
    assert err.value.field == "action"
    with pytest.raises(crud.NotFound):
        crud.audit(db=db, action="download", trial_id=999)
    with pytest.raises(crud.InvalidInput):
        crud.audit_log(db=db, limit=0)


# --------------------------------------------------------------------------- restart


def test_data_survives_a_server_restart(db_url: str) -> None:
    first = make_engine(db_url)
    with make_session_factory(first)() as db:
        subject_id, session_id = _visit(db)
        trial = _trial(db, session_id)
        crud.finish_trial(db=db, trial_id=trial.id, state="completed", summary={"cycles": 30})
        crud.add_recording(db=db, trial_id=trial.id, path="t.mcap", size_bytes=3, sha256="ab" * 32)
        crud.add_snapshot(
            db=db, subject_id=subject_id, session_id=session_id, trial_id=trial.id,
            blobs=[_snap(5), _snap(6)], format_version=1, bins_left=12, bins_right=10,
        )  # fmt: skip
        crud.close_session(db=db, session_id=session_id)
        crud.audit(db=db, action="session_close", session_id=session_id)
        db.commit()
        started = crud.get_session(db=db, session_id=session_id).started_at
    first.dispose()

    upgrade(db_url)  # what the server does on every start
    second = make_engine(db_url)
    try:
        with make_session_factory(second)() as db:
            subject = crud.get_subject_by_code(db=db, code="S01")
            assert subject is not None and subject.id == subject_id
            session = crud.get_session(db=db, session_id=session_id)
            assert session.closed_at is not None
            assert session.started_at == started and session.started_at.tzinfo == UTC
            (trial_back,) = crud.trials_for_subject(db=db, subject_id=subject_id)
            assert (trial_back.state, trial_back.summary) == ("completed", {"cycles": 30})
            rec = crud.recording_for_trial(db=db, trial_id=trial_back.id)
            assert rec is not None and rec.path == "t.mcap"
            snap = crud.latest_snapshot(db=db, subject_id=subject_id)
            assert snap is not None and snap.bins == 22 and snap.format_version == 1
            assert crud.snapshot_blobs(snap) == [_snap(5), _snap(6)]
            assert crud.audit_log(db=db)[0].action == "session_close"
    finally:
        second.dispose()


def test_trial_states_and_tasks_are_the_code_bases_one_enum_and_table() -> None:
    from app.db.models import FINAL_TRIAL_STATES, TASKS, TRIAL_STATES
    from controller.core.messages import TrialState
    from controller.core.tasks import TASK_NAMES

    assert tuple(s.value for s in TrialState) == TRIAL_STATES
    assert tuple(s.value for s in TrialState if s.final) == FINAL_TRIAL_STATES
    assert TASKS == TASK_NAMES


def test_sessions_of_a_subject_oldest_first(db: OrmSession) -> None:
    a = crud.create_subject(db=db, code="S-A")
    b = crud.create_subject(db=db, code="S-B")
    first = crud.create_session(db=db, subject_id=a.id)
    crud.create_session(db=db, subject_id=b.id)
    second = crud.create_session(db=db, subject_id=a.id)
    assert [s.id for s in crud.sessions_for_subject(db=db, subject_id=a.id)] == [
        first.id,
        second.id,
    ]
    with pytest.raises(crud.NotFound):
        crud.sessions_for_subject(db=db, subject_id=999)
