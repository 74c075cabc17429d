"""What resumes and what is shown follows the order things happened, not the wall clock.

A wall clock that steps back (NTP, a dead RTC battery, a technician setting the time) must
not resume an older replay-buffer snapshot or hide a fault (issue 18).
"""

from __future__ import annotations

import itertools
from collections import deque
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.clinic.recordings import RecordingStore
from app.clinic.visits import Visits
from app.db import crud
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.supervisor import CountingDeque, Supervisor
from controller.adaptation.adapter import SideAdapter
from controller.core.config import AdaptationConfig
from controller.core.faults import FaultKind, RuntimeFault


def _blob(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    return SideAdapter(AdaptationConfig(), rng.normal(size=(2, 8)), rng.normal(size=2)).snapshot()


def test_a_backwards_clock_step_does_not_change_which_snapshot_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"sqlite:///{tmp_path / 'hipexo.db'}"
    upgrade(url)
    engine = make_engine(url)
    factory = make_session_factory(engine)
    (tmp_path / "recordings").mkdir()
    visits = Visits(factory, RecordingStore(tmp_path / "recordings"), lambda: None, tmp_path)
    subject = visits.subject_by_code("CLOCK-1", create=True)["id"]
    first = visits.start_session(subject)["id"]
    now = datetime.now(UTC)
    with factory() as db:
        monkeypatch.setattr(crud, "utcnow", lambda: now)
        older = crud.add_snapshot(
            db=db, subject_id=subject, session_id=first, trial_id=None,
            blobs=[_blob(1), _blob(2)], format_version=1, bins_left=1, bins_right=1,
        )  # fmt: skip
        # The clock steps back an hour before the visit's second trial ends.
        monkeypatch.setattr(crud, "utcnow", lambda: now - timedelta(hours=1))
        newer = crud.add_snapshot(
            db=db, subject_id=subject, session_id=first, trial_id=None,
            blobs=[_blob(3), _blob(4)], format_version=1, bins_left=3, bins_right=4,
        )  # fmt: skip
        db.commit()
        assert newer.created_at < older.created_at
        newer_id = newer.id
    monkeypatch.undo()
    visits.close_session(first)
    resumed = visits.start_session(subject, resume=True)
    assert resumed["restored_bins"] == 7  # the last stored buffer, 3 + 4 bins
    with factory() as db:
        assert crud.get_session(db=db, session_id=resumed["id"]).restored_snapshot_id == newer_id
    engine.dispose()


def test_runtime_faults_are_shown_by_sequence_even_when_the_clock_steps_back() -> None:
    sup = Supervisor.__new__(Supervisor)  # only the fault bookkeeping, no processes
    ring = CountingDeque(maxlen=3)
    sup.runtime = SimpleNamespace(faults=ring)  # type: ignore[assignment]
    sup._faults = deque(maxlen=50)
    sup._fault_ids = itertools.count(1)
    sup._seen_runtime_faults = 0
    exited, adaptation = FaultKind.CONTROLLER_EXITED, FaultKind.ADAPTATION_EXITED
    ring.append(RuntimeFault(exited, "controller process exited (-9)", at=1000.0))
    sup._collect_runtime_faults()
    # The clock is stepped back: the next fault carries an earlier time.
    ring.append(RuntimeFault(adaptation, "adaptation process exited (-9)", at=400.0))
    # A trial's own fault comes with its result (routed by its kind, not its text).
    ring.append(RuntimeFault(FaultKind.TRIAL_FAULTED, "controller process exited", 3, at=400.0))
    sup._collect_runtime_faults()
    # More than the ring holds between two looks: the newest ones are shown.
    for n in range(5):
        ring.append(RuntimeFault(exited, f"controller process exited ({n})", at=10.0 - n))
    sup._collect_runtime_faults()
    shown = [f.message for f in sup._faults]
    assert shown == [
        "controller process exited (-9)",
        "adaptation process exited (-9)",
        "controller process exited (2)",
        "controller process exited (3)",
        "controller process exited (4)",
    ]
    ids = [f.id for f in sup._faults]
    assert ids == sorted(ids)
