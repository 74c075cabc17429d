"""Stop's and E-STOP's audit rows are kept like outcomes: filed durably the moment the
action is taken, stored once the database takes them, never lost to a lock (before: a
Stop while the database was locked lost its row, with a thread's traceback in the log)."""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.clinic.audit_aside import PENDING_DIR, AsideAudits
from app.db import crud
from app.db.actor import Actor, acting
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task

SPEC = TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)


@pytest.fixture
def db_file(tmp_path: Path) -> Path:
    path = tmp_path / "hipexo.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture
def factory(db_file: Path) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(f"sqlite:///{db_file}")
    yield make_session_factory(engine)
    engine.dispose()


def _trial(factory: sessionmaker[Session]) -> int:
    with factory() as db:
        subject = crud.create_subject(db=db, code="AUD-1")
        sess = crud.create_session(db=db, subject_id=subject.id)
        trial = crud.create_trial(db=db, session_id=sess.id, spec=SPEC)
        db.commit()
        return trial.id


def _rows(factory: sessionmaker[Session], action: str) -> list[crud.AuditLog]:
    with factory() as db:
        return [e for e in crud.audit_log(db=db) if e.action == action]


def _until(what: str, check: object, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_stop_while_the_database_is_locked_keeps_its_audit_row(
    tmp_path: Path, db_file: Path, factory: sessionmaker[Session]
) -> None:
    trial_id = _trial(factory)
    recordings = tmp_path / "recordings"
    lock = sqlite3.connect(db_file, timeout=0.1, isolation_level=None)
    lock.execute("BEGIN EXCLUSIVE")  # another process holds the database
    try:
        audits = AsideAudits(factory, recordings)
        pressed = datetime.now(UTC)
        with acting(Actor("api", "10.0.0.7:5123")):
            audits.add("stop_request", trial_id)  # returns at once
        assert len(list((recordings / PENDING_DIR).glob("*.json"))) == 1  # filed durably
        time.sleep(6.0)  # past SQLite's 5 s busy timeout: the first write was refused
        assert audits.pending() == 1
    finally:
        lock.rollback()
        lock.close()
    _until("the row to be stored", lambda: audits.pending() == 0)
    (row,) = _rows(factory, "stop_request")
    assert (row.actor, row.client_addr, row.trial_id) == ("api", "10.0.0.7:5123", trial_id)
    assert abs((row.at.replace(tzinfo=UTC) - pressed).total_seconds()) < 2.0  # its true time
    assert "stored late" in row.detail["note"]
    assert list((recordings / PENDING_DIR).glob("*.json")) == []


def test_rows_a_killed_server_left_are_stored_by_the_next(
    tmp_path: Path, factory: sessionmaker[Session]
) -> None:
    trial_id = _trial(factory)
    folder = tmp_path / "recordings" / PENDING_DIR
    folder.mkdir(parents=True)
    row = {
        "action": "estop",
        "trial_id": trial_id,
        "detail": {"trial": trial_id},
        "actor": "dashboard",
        "client": None,
        "at": "2026-01-02T03:04:05+00:00",
    }
    (folder / "00000000000000000001-estop.json").write_text(json.dumps(row))
    audits = AsideAudits(factory, tmp_path / "recordings")  # the next server's start
    _until("the left row to be stored", lambda: audits.pending() == 0)
    (stored,) = _rows(factory, "estop")
    assert stored.actor == "dashboard" and stored.at.year == 2026 and stored.at.month == 1
