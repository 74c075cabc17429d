"""Re-donning and per-task heel-strike calibration in the clinic service, against a real
database, a real MCAP recording of a footswitch walk, and a fake supervisor that keeps
what the service hands it (no processes)."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.clinic.recordings import RecordingStore
from app.clinic.service import Clinic
from app.db import crud
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.settings import prepare_data_dir, secure_sqlite_file
from controller.control.gait_events import FootswitchModel, fit_heel_strike_offset, task_key
from controller.core.config import Config, load_config
from controller.core.messages import TrialState
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from controller.recording.recorder import Recorder, trial_metadata
from controller.sim import gait


@dataclass
class FakeSupervisor:
    recordings_dir: Path
    running_trial: int | None = None
    starts: list[dict[str, Any]] = field(default_factory=list)
    readings: list[int | None] = field(default_factory=list)
    cfg: Config = field(default_factory=load_config)

    def reserve(self) -> None:
        return None

    def release(self) -> None:
        return None

    def start_trial(self, trial_id: int, *args: Any, **kwargs: Any) -> None:
        self.starts.append({"trial_id": trial_id, **kwargs})

    def read_standing(self, code: str, donning: int | None = None) -> tuple[float, float]:
        self.readings.append(donning)
        return (1.0 + 0.1 * len(self.readings), -2.0)


@pytest.fixture
def clinic(tmp_path: Path) -> Iterator[tuple[Clinic, FakeSupervisor, sessionmaker[Session]]]:
    data = tmp_path / "data"
    prepare_data_dir(data)
    url = f"sqlite:///{data / 'hipexo.db'}"
    secure_sqlite_file(url)
    upgrade(url)
    engine = make_engine(url)
    factory = make_session_factory(engine)
    sup = FakeSupervisor(data / "recordings")
    yield Clinic(factory, sup, RecordingStore(data / "recordings")), sup, factory  # type: ignore[arg-type]
    engine.dispose()


def _visit(factory: sessionmaker[Session], code: str = "S1") -> tuple[int, int]:
    with factory() as db:
        subject = crud.get_subject_by_code(db=db, code=code) or crud.create_subject(
            db=db, code=code
        )
        sess = crud.create_session(db=db, subject_id=subject.id)
        db.commit()
        return subject.id, sess.id


def _finish(factory: sessionmaker[Session], trial_id: int) -> None:
    with factory() as db:
        crud.finish_trial(db=db, trial_id=trial_id, state=TrialState.COMPLETED.value)
        db.commit()


def test_a_trial_after_re_donning_needs_a_zero_first(
    clinic: tuple[Clinic, FakeSupervisor, sessionmaker[Session]],
) -> None:
    service, sup, factory = clinic
    _, sid = _visit(factory)
    z = service.zero(sid)
    first = service.start_trial(
        sid, TrialSpec(Task.LG, 1.0, 0.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)
    )
    _finish(factory, first)
    with pytest.raises(crud.Conflict, match="re-donned: zero again"):
        service.start_trial(
            sid,
            TrialSpec(Task.LG, 1.0, 0.0, heel_strikes=HeelStrikeSource.FORCE_PLATE),
            redonned=True,
        )
    z2 = service.zero(sid, redonned=True)
    assert z2["donning"] == z["donning"] + 1
    # The device read the new donning, and the trial after it runs on that donning.
    assert sup.readings[1] == sup.readings[0] + 1  # type: ignore[operator]
    second = service.start_trial(
        sid,
        TrialSpec(Task.LG, 1.0, 0.0, heel_strikes=HeelStrikeSource.FORCE_PLATE),
        redonned=True,
    )
    assert sup.starts[-1]["trial_id"] == second
    assert sup.starts[-1]["donning"] == sup.readings[1]
    assert sup.starts[-1]["zero_offsets_deg"] == (z2["left_deg"], z2["right_deg"])


def _footswitch_recording(path: Path, trial_id: int, seconds: float = 40.0) -> np.ndarray:
    """A simulated walk recorded as the runtime records it: hip angles every tick and
    the footswitch's heel strikes as gait events. Returns the expected per-side fit."""
    rec = gait.simulate(gait.make_subject("hemiplegic", 5), [gait.Segment("LG", 0.6, seconds)], 1)
    switch = FootswitchModel()
    events = [switch.events(rec.heel_strike_indices(s), len(rec), 10 + s) for s in range(2)]
    out = Recorder(
        path, trial_metadata(subject_code="S1", session_id=1, trial_id=trial_id, config="{}"),
        fsync=False,
    ).start()  # fmt: skip
    t0 = out.now_ns()
    for k in range(len(rec)):
        ns = t0 + k * 10_000_000
        out.record(
            "/hip/angles", {"left_deg": rec.hip_deg[k, 0], "right_deg": rec.hip_deg[k, 1]}, ns
        )
        for s, name in enumerate(("left", "right")):
            if k in set(events[s].tolist()):
                out.record(
                    "/gait/events",
                    {"side": name, "kind": "heel_strike", "source": "footswitch"},
                    ns,
                )
    out.close()
    return np.array(
        [
            fit_heel_strike_offset([(rec.hip_deg[:, s], events[s])])["offset_fraction"]
            for s in range(2)
        ]
    )


def test_calibration_is_stored_with_the_subject_and_applied_on_the_next_visit(
    clinic: tuple[Clinic, FakeSupervisor, sessionmaker[Session]],
) -> None:
    service, sup, factory = clinic
    subject_id, sid = _visit(factory)
    walk = service.start_trial(
        sid, TrialSpec(Task.LG, 0.6, 0.0, heel_strikes=HeelStrikeSource.FOOTSWITCH)
    )
    expected = _footswitch_recording(service.store.path_for(walk), walk)
    _finish(factory, walk)
    with factory() as db:
        rec = service.store.finish(walk)
        assert rec is not None
        crud.add_recording(
            db=db, trial_id=walk, path=rec.relative, size_bytes=rec.size_bytes, sha256=rec.sha256
        )
        db.commit()
    # A force-plate trial cannot calibrate.
    fp = service.start_trial(
        sid, TrialSpec(Task.LG, 0.6, 0.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)
    )
    _finish(factory, fp)
    with pytest.raises(crud.Conflict, match="needs a footswitch walk"):
        service.calibrate_heel_strikes(fp)
    stored = service.calibrate_heel_strikes(walk)
    assert stored["task"] == task_key("LG", 0.6, 0.0)
    np.testing.assert_allclose(
        [stored["left_offset_fraction"], stored["right_offset_fraction"]], expected, atol=0.011
    )
    with factory() as db:
        crud.close_session(db=db, session_id=sid)
        db.commit()
    # The next visit: kinematic trials of that task get it, other tasks and sources not.
    _, sid2 = _visit(factory)
    service.start_trial(sid2, TrialSpec(Task.LG, 0.6, 0.0, heel_strikes=HeelStrikeSource.KINEMATIC))
    assert sup.starts[-1]["heel_strike_calibration"] == pytest.approx(tuple(expected), abs=0.011)
    service.start_trial(sid2, TrialSpec(Task.LG, 1.0, 0.0, heel_strikes=HeelStrikeSource.KINEMATIC))
    assert sup.starts[-1]["heel_strike_calibration"] is None
    service.start_trial(
        sid2, TrialSpec(Task.LG, 0.6, 0.0, heel_strikes=HeelStrikeSource.FORCE_PLATE)
    )
    assert sup.starts[-1]["heel_strike_calibration"] is None
    with factory() as db:
        row = crud.latest_heel_strike_calibration(
            db=db, subject_id=subject_id, task=task_key("LG", 0.6, 0.0)
        )
        assert row is not None and row.session_id == sid


def test_a_trials_note_is_kept_exported_and_checked(
    clinic: tuple[Clinic, FakeSupervisor, sessionmaker[Session]],
) -> None:
    """A trial option travels whole: the note a clinician typed is in the trial's row and
    the visit's export; an over-long one is refused before anything is stored."""
    service, _sup, factory = clinic
    _, sid = _visit(factory)
    note = "  left cuff loose at 2 min; patient tired  "
    spec = TrialSpec(Task.LG, 1.0, heel_strikes=HeelStrikeSource.FORCE_PLATE, note=note)
    trial_id = service.start_trial(sid, spec)
    _finish(factory, trial_id)
    with factory() as db:
        stored = crud.get_trial(db=db, trial_id=trial_id).spec
    assert stored is not None and stored["note"] == note.strip()
    export = service.export_session(sid)
    with zipfile.ZipFile(export.path) as zf:
        listing = json.loads(zf.read("session.json"))["trials"]
    assert [t["spec"]["note"] for t in listing] == [note.strip()]
    with pytest.raises(crud.InvalidInput, match="at most 500") as err:
        service.start_trial(sid, TrialSpec(Task.LG, 1.0, note="x" * 501))
    assert err.value.field == "note"
    with factory() as db:
        assert [t.id for t in crud.trials_for_session(db=db, session_id=sid)] == [trial_id]
