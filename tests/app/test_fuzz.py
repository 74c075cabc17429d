"""Bad API input (issue 8, part 5): schema fuzzing, oversized bodies, path tricks, snapshots.

The app runs in-process (ASGI). ``POST /api/sessions/{id}/trials`` would start the real
runtime (controller, adaptation and simulated-device processes) whenever the fuzzer hits
an open session with a valid body, so in these tests the supervisor's ``start_trial`` is
replaced by a stub that only records the call: the route then answers 201 and
``supervisor.running_trial`` stays None (so later trials can start too, and ``stop`` on
such a trial is a 409). A stub that raised would make the route answer 503, itself a 5xx,
which would hide the server errors the fuzzer is looking for.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance
from sqlalchemy import text

from app.db import crud
from app.db.models import Recording, Snapshot
from app.server import create_app
from app.settings import Settings
from controller.adaptation.adapter import SNAPSHOT_VERSION, SideAdapter, SnapshotError
from controller.core.config import AdaptationConfig, load_config
from controller.core.spec import TrialSpec
from controller.core.tables import HeelStrikeSource
from controller.core.tasks import Task
from tests.app.conftest import TOKEN

AUTH = {"Authorization": f"Bearer {TOKEN}"}
SPEC = TrialSpec(Task.LG, 1.0, adapt=False, heel_strikes=HeelStrikeSource.FORCE_PLATE)
SECRET = b"not a recording: outside the recordings folder\n"
#: Not the default (5 s): the app's database connections must take it from the config.
BUSY_TIMEOUT_S = 2.5


def _build_app(data: Path) -> tuple[FastAPI, list[tuple[Any, ...]]]:
    """The clinic app on ``data``, with the runtime start stubbed out (module docstring)."""
    (data / "recordings").mkdir(parents=True)
    config = load_config()
    storage = dataclasses.replace(config.storage, database_busy_timeout_s=BUSY_TIMEOUT_S)
    settings_ = Settings(
        data_dir=data,
        database_url=f"sqlite:///{data / 'hipexo.db'}",
        token=TOKEN,
        config=dataclasses.replace(config, storage=storage),
    )
    app = create_app(settings_)
    calls: list[tuple[Any, ...]] = []

    def start_trial_stub(*args: Any, **kwargs: Any) -> Path:
        calls.append(args)
        return settings_.recordings_dir / f"trial-{int(args[0]):06d}.mcap"

    app.state.hipexo.supervisor.start_trial = start_trial_stub
    return app, calls


def _seed(app: FastAPI) -> dict[str, int]:
    """A subject, an open session, a finished trial with a real recording file: small ids
    (which the fuzzer draws often) then reach existing rows, not only 404s."""
    state = app.state.hipexo
    rec_file = state.settings.recordings_dir / "trial-000001.mcap"
    rec_file.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    with state.sessions() as db:
        subject = crud.create_subject(db=db, code="FUZZ-1")
        sess = crud.create_session(db=db, subject_id=subject.id)
        trial = crud.create_trial(db=db, session_id=sess.id, spec=SPEC)
        crud.finish_trial(db=db, trial_id=trial.id, state="completed", summary={"ok": True})
        rec = crud.add_recording(
            db=db,
            trial_id=trial.id,
            path=rec_file.name,
            size_bytes=rec_file.stat().st_size,
            sha256=hashlib.sha256(rec_file.read_bytes()).hexdigest(),
        )
        db.commit()
        return {"subject": subject.id, "session": sess.id, "trial": trial.id, "recording": rec.id}


# --------------------------------------------------------------------------- fuzzing


@pytest.fixture(scope="module")
def fuzz_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FastAPI]:
    app, _calls = _build_app(tmp_path_factory.mktemp("fuzz") / "data")
    _seed(app)
    try:
        yield app
    finally:
        app.state.hipexo.supervisor.shutdown()


#: SQLite (and PostgreSQL BIGINT) ids are signed 64-bit; larger path ids hit a known bug
#: (see test_huge_ids_are_refused_not_a_server_error) and are checked there, not here.
MAX_DB_INT = 2**63 - 1


def _huge_id(case: Any) -> bool:
    values = (case.path_parameters or {}).values()
    return any(isinstance(v, int) and not -MAX_DB_INT - 1 <= v <= MAX_DB_INT for v in values)


def _fuzz(app: FastAPI, mode: schemathesis.GenerationMode, examples: int) -> dict[str, int]:
    """Every operation of the app's OpenAPI schema, ``examples`` seeded cases each.

    (The schemathesis pytest plugin's ``from_fixture`` does not work with this pytest, so
    the operations' Hypothesis strategies are driven directly.)"""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = [result.ok() for result in schema.get_all_operations()]
    # Closing sessions last lets the trial route meet the seeded open session.
    operations.sort(key=lambda op: op.path.endswith("/close"))
    assert len(operations) >= 16
    seen: dict[str, int] = {}
    for op in operations:

        @given(case=op.as_strategy(generation_mode=mode))
        @settings(
            max_examples=examples,
            derandomize=True,
            database=None,
            deadline=None,
            suppress_health_check=list(HealthCheck),
        )
        def run(case: Any) -> None:
            if _huge_id(case):
                return
            # A generous read timeout: the export and the visit report draw a figure and
            # set a PDF, seconds on a loaded 2-core machine (never a failure on timing).
            response = case.call(headers=AUTH, timeout=120)
            checks: list[Any] = [not_a_server_error]
            if response.status_code != 422:  # see test_422_bodies_match_the_documented_schema
                checks.append(response_schema_conformance)
            case.validate_response(response, checks=checks, headers=AUTH)
            key = f"{case.method.upper()} {case.path} -> {response.status_code}"
            seen[key] = seen.get(key, 0) + 1

        try:
            run()
        except Unsatisfiable:
            # An operation without parameters or body has no negative data to generate.
            assert mode is schemathesis.GenerationMode.NEGATIVE, op.path
    return seen


@pytest.mark.parametrize("mode", list(schemathesis.GenerationMode))
def test_fuzzed_requests_never_get_a_server_error(
    fuzz_app: FastAPI, mode: schemathesis.GenerationMode
) -> None:
    """With the token: no 5xx, and responses with a documented status match the schema."""
    seen = _fuzz(fuzz_app, mode, examples=15)
    assert all(int(k.rsplit(" ", 1)[1]) < 500 for k in seen)
    statuses = {int(k.rsplit(" ", 1)[1]) for k in seen}
    if mode is schemathesis.GenerationMode.POSITIVE:
        # The fuzzer reached real rows (the seeded ones, new subjects), not only errors.
        assert {200, 201, 404} <= statuses, seen
    else:
        assert 422 in statuses, seen


@pytest.mark.parametrize(
    "url",
    [
        "/api/recordings/99999999999999999999999/download",
        "/api/subjects/99999999999999999999999",
        "/api/trials/-99999999999999999999999",
        "/api/sessions/99999999999999999999999",
    ],
)
def test_huge_ids_are_refused_not_a_server_error(fuzz_app: FastAPI, url: str) -> None:
    with TestClient(fuzz_app, raise_server_exceptions=False) as c:
        r = c.get(url, headers=AUTH)
    assert r.status_code in (404, 422), r.status_code


def test_the_database_waits_for_a_lock_as_long_as_configured(fuzz_app: FastAPI) -> None:
    """[storage] database_busy_timeout_s is SQLite's busy timeout on the app's connections."""
    with fuzz_app.state.hipexo.sessions() as db:
        assert db.execute(text("PRAGMA busy_timeout")).scalar() == BUSY_TIMEOUT_S * 1000


def test_422_bodies_match_the_documented_schema(fuzz_app: FastAPI) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", fuzz_app)
    op = schema["/api/subjects"]["POST"]
    case = op.Case(body={"code": "Jane Doe"}, media_type="application/json")
    response = case.call(headers=AUTH)
    assert response.status_code == 422
    case.validate_response(response, checks=[response_schema_conformance], headers=AUTH)


# --------------------------------------------------------------------------- explicit cases


@pytest.fixture
def app_and_ids(tmp_path: Path) -> Iterator[tuple[FastAPI, dict[str, int]]]:
    app, _calls = _build_app(tmp_path / "data")
    ids = _seed(app)
    try:
        yield app, ids
    finally:
        app.state.hipexo.supervisor.shutdown()


@pytest.fixture
def client(app_and_ids: tuple[FastAPI, dict[str, int]]) -> Iterator[TestClient]:
    with TestClient(app_and_ids[0]) as c:
        c.headers.update(AUTH)
        yield c


BODY_ROUTES = ("/api/subjects", "/api/subjects/1/sessions", "/api/sessions/1/trials")


@pytest.mark.parametrize("url", BODY_ROUTES)
def test_oversized_bodies_are_refused(client: TestClient, url: str) -> None:
    limit = client.app.state.hipexo.settings.max_body_bytes  # type: ignore[attr-defined]
    big = b'{"code": "' + b"A" * (limit + 1) + b'"}'
    r = client.post(url, content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413, (url, r.status_code)
    # A content-length that is not a number is refused the same way.
    r = client.post(
        url, content=b"{}", headers={"content-type": "application/json", "content-length": "1e9"}
    )
    assert r.status_code in (400, 413), (url, r.status_code)


def test_oversized_chunked_body_is_refused(client: TestClient) -> None:
    limit = client.app.state.hipexo.settings.max_body_bytes  # type: ignore[attr-defined]

    def chunks() -> Iterator[bytes]:
        yield b'{"code": "CHUNKED-1"'
        for _ in range(4 * limit // 4096 + 1):
            yield b" " * 4096
        yield b"}"

    r = client.post("/api/subjects", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code in (413, 422), r.status_code
    assert [s["code"] for s in client.get("/api/subjects").json()] == ["FUZZ-1"]


@pytest.mark.parametrize(
    "url",
    [
        "/api/recordings/..%2F..%2Fetc%2Fpasswd/download",
        "/api/recordings/../../etc/passwd/download",
        "/api/recordings/%2Fetc%2Fpasswd/download",
        "/api/recordings/-1/download",
        "/api/recordings/0/download",
        "/api/recordings/1.5/download",
    ],
)
def test_path_tricks_in_download_urls_are_refused(client: TestClient, url: str) -> None:
    r = client.get(url)
    assert r.status_code in (404, 422), (url, r.status_code)
    assert b"root:" not in r.content


def test_trial_start_reaches_the_stub_and_starts_no_process(
    client: TestClient, app_and_ids: tuple[FastAPI, dict[str, int]]
) -> None:
    app, ids = app_and_ids
    sup = app.state.hipexo.supervisor
    r = client.post(f"/api/sessions/{ids['session']}/trials", json={"task": "LG", "speed_mps": 1})
    assert r.status_code == 201 and r.json()["state"] == "running", r.text
    assert sup.running_trial is None
    # (The runtime's worker processes are warm from the server's start; the stub only
    # keeps the trial from reaching them.)
    assert client.post(f"/api/trials/{r.json()['id']}/stop").status_code == 409


def test_download_serves_the_real_recording(
    client: TestClient, app_and_ids: tuple[FastAPI, dict[str, int]]
) -> None:
    r = client.get(f"/api/recordings/{app_and_ids[1]['recording']}/download")
    assert r.status_code == 200 and r.content.startswith(b"\x89MCAP0")


def _trial_with_recording(app: FastAPI, session_id: int, path: str) -> int:
    """A finished trial whose recording row points at ``path`` (relative, as crud demands)."""
    state = app.state.hipexo
    with state.sessions() as db:
        trial = crud.create_trial(db=db, session_id=session_id, spec=SPEC)
        crud.finish_trial(db=db, trial_id=trial.id, state="completed")
        rec = crud.add_recording(db=db, trial_id=trial.id, path=path, size_bytes=1, sha256="0" * 64)
        db.commit()
        return rec.id


def test_symlink_out_of_the_recordings_folder_is_not_served(
    client: TestClient, app_and_ids: tuple[FastAPI, dict[str, int]]
) -> None:
    app, ids = app_and_ids
    state = app.state.hipexo
    secret = state.settings.data_dir / "secret.txt"
    secret.write_bytes(SECRET)
    link = state.settings.recordings_dir / "trial-evil.mcap"
    os.symlink(secret, link)
    dir_link = state.settings.recordings_dir / "up"
    os.symlink(state.settings.data_dir, dir_link, target_is_directory=True)
    for rel in (link.name, "up/secret.txt"):
        rec_id = _trial_with_recording(app, ids["session"], rel)
        r = client.get(f"/api/recordings/{rec_id}/download")
        assert r.status_code == 404, (rel, r.status_code)
        assert SECRET not in r.content
    # The session export skips them too.
    r = client.get(f"/api/sessions/{ids['session']}/export")
    assert r.status_code == 200 and SECRET not in r.content
    assert secret.read_bytes() == SECRET


def test_recording_row_with_an_escaping_path_is_not_served(
    client: TestClient, app_and_ids: tuple[FastAPI, dict[str, int]]
) -> None:
    """crud refuses '..' and absolute paths; a row that has one anyway (an old database,
    a hand edit) is still refused by the route, which resolves the path."""
    app, ids = app_and_ids
    state = app.state.hipexo
    (state.settings.data_dir / "secret.txt").write_bytes(SECRET)
    for bad in ("../secret.txt", str(state.settings.data_dir / "secret.txt")):
        with pytest.raises(crud.InvalidInput), state.sessions() as db:
            crud.add_recording(
                db=db, trial_id=ids["trial"], path=bad, size_bytes=1, sha256="0" * 64
            )
        rec_id = _trial_with_recording(app, ids["session"], "placeholder.mcap")
        with state.sessions() as db:
            db.get(Recording, rec_id).path = bad  # type: ignore[union-attr]
            db.commit()
        r = client.get(f"/api/recordings/{rec_id}/download")
        assert r.status_code == 404, (bad, r.status_code)
        assert SECRET not in r.content


# --------------------------------------------------------------------------- snapshots


def _good_blobs(cfg: AdaptationConfig) -> list[bytes]:
    rng = np.random.default_rng(8)
    return [
        SideAdapter(cfg, rng.normal(0, 0.1, (2, 80)), rng.normal(0, 0.1, 2), side=s).snapshot()
        for s in (0, 1)
    ]


def _bad_blobs(good: bytes) -> dict[str, bytes]:
    header = struct.Struct("<8sI32sQ")
    magic, _version, digest, length = header.unpack_from(good)
    payload = good[header.size :]
    flipped = bytearray(good)
    flipped[-10] ^= 0xFF
    return {
        "empty": b"",
        "truncated header": good[:20],
        "truncated payload": good[:-7],
        "flipped byte": bytes(flipped),
        "bad magic": b"NOTHIPEX" + good[8:],
        "wrong version": header.pack(magic, SNAPSHOT_VERSION + 1, digest, length) + payload,
        "version zero": header.pack(magic, 0, digest, length) + payload,
        "random bytes": np.random.default_rng(3).bytes(len(good)),
        "valid header, junk payload": header.pack(
            magic, SNAPSHOT_VERSION, hashlib.sha256(b"x" * 64).digest(), 64
        )
        + b"x" * 64,
    }


def _store_good(app: FastAPI, ids: dict[str, int], blobs: list[bytes]) -> int:
    with app.state.hipexo.sessions() as db:
        snap = crud.add_snapshot(
            db=db,
            subject_id=ids["subject"],
            session_id=ids["session"],
            trial_id=ids["trial"],
            blobs=blobs,
            format_version=SNAPSHOT_VERSION,
            bins_left=0,
            bins_right=0,
        )
        db.commit()
        return snap.id


def _assert_latest_is(app: FastAPI, ids: dict[str, int], snap_id: int, good: list[bytes]) -> None:
    cfg = app.state.hipexo.settings.config.adaptation
    with app.state.hipexo.sessions() as db:
        latest = crud.latest_snapshot(db=db, subject_id=ids["subject"])
        assert latest is not None and latest.id == snap_id
        blobs = crud.snapshot_blobs(latest)
    assert blobs == good
    for blob in blobs:
        SideAdapter.restore(cfg, blob)


def test_corrupt_and_wrong_version_blobs_cannot_be_restored() -> None:
    cfg = AdaptationConfig()
    good = _good_blobs(cfg)
    restored = SideAdapter.restore(cfg, good[0])
    assert np.array_equal(restored.w, SideAdapter.restore(cfg, good[0]).w)
    for name, bad in _bad_blobs(good[0]).items():
        with pytest.raises(SnapshotError) as err:
            SideAdapter.restore(cfg, bad)
        if "version" in name:
            assert "version" in str(err.value), name


def test_corrupt_stored_snapshot_is_refused_and_not_overwritten(
    client: TestClient, app_and_ids: tuple[FastAPI, dict[str, int]]
) -> None:
    """A stored container whose bytes no longer match its checksum is refused at read (and
    a trial that would resume from it answers 422, not 5xx); the row stays as it was."""
    app, ids = app_and_ids
    good = _good_blobs(app.state.hipexo.settings.config.adaptation)
    snap_id = _store_good(app, ids, good)
    _assert_latest_is(app, ids, snap_id, good)
    with app.state.hipexo.sessions() as db:
        row = db.get(Snapshot, snap_id)
        assert row is not None
        data = bytearray(row.data)
        data[-3] ^= 0x55
        row.data = bytes(data)
        db.commit()
        before = (bytes(row.data), row.checksum)
    with app.state.hipexo.sessions() as db, pytest.raises(crud.InvalidInput, match="checksum"):
        crud.snapshot_blobs(crud.latest_snapshot(db=db, subject_id=ids["subject"]))  # type: ignore[arg-type]
    n_trials = len(client.get(f"/api/subjects/{ids['subject']}/trials").json())
    r = client.post(f"/api/sessions/{ids['session']}/trials", json={"task": "LG", "speed_mps": 1})
    assert r.status_code == 422 and "corrupt" in r.json()["detail"], r.text
    assert len(client.get(f"/api/subjects/{ids['subject']}/trials").json()) == n_trials
    assert client.get(f"/api/subjects/{ids['subject']}/buffer").json()["snapshot_id"] == snap_id
    with app.state.hipexo.sessions() as db:
        row = db.get(Snapshot, snap_id)
        assert row is not None and (bytes(row.data), row.checksum) == before


def _import_snapshot(app: FastAPI, ids: dict[str, int], blobs: list[bytes]) -> None:
    """What a snapshot import must do: the store itself refuses blobs it cannot restore."""
    with app.state.hipexo.sessions() as db:
        try:
            crud.add_snapshot(
                db=db,
                subject_id=ids["subject"],
                session_id=ids["session"],
                trial_id=None,
                blobs=blobs,
                format_version=SNAPSHOT_VERSION,
                bins_left=0,
                bins_right=0,
            )
            db.commit()
        except Exception:
            db.rollback()
            raise


def test_corrupt_or_wrong_version_import_is_refused_keeping_the_good_snapshot(
    app_and_ids: tuple[FastAPI, dict[str, int]],
) -> None:
    app, ids = app_and_ids
    good = _good_blobs(app.state.hipexo.settings.config.adaptation)
    snap_id = _store_good(app, ids, good)
    for name, bad in _bad_blobs(good[0]).items():
        with pytest.raises((crud.InvalidInput, SnapshotError)):
            _import_snapshot(app, ids, [bad, good[1]])
        _assert_latest_is(app, ids, snap_id, good)
        assert name


def test_validated_import_keeps_the_good_snapshot(
    app_and_ids: tuple[FastAPI, dict[str, int]],
) -> None:
    """Restoring each blob before storing it (what the supervisor does before a trial)
    refuses every bad variant; the database still holds the previous good snapshot."""
    app, ids = app_and_ids
    cfg = app.state.hipexo.settings.config.adaptation
    good = _good_blobs(cfg)
    snap_id = _store_good(app, ids, good)
    for name, bad in _bad_blobs(good[1]).items():
        with pytest.raises(SnapshotError):
            blobs = [good[0], bad]
            for blob in blobs:
                SideAdapter.restore(cfg, blob)
            _import_snapshot(app, ids, blobs)
        _assert_latest_is(app, ids, snap_id, good)
        assert name


# --------------------------------------------------------------------------- schemathesis run


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The stubbed app (module docstring) served by uvicorn in this process, for the
    schemathesis command line: its stateful phase and resource checks need a real run."""
    import threading

    import uvicorn

    from tests.app.conftest import free_port

    app, _calls = _build_app(tmp_path_factory.mktemp("fuzz-run") / "data")
    _seed(app)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=server.run, name="fuzz-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "the fuzz server did not start"
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(15)
        app.state.hipexo.supervisor.shutdown()


@pytest.mark.timeout(900)  # the run's own limit below; pytest's default 300 s cut it first
def test_schemathesis_run_with_all_checks_finds_no_failure(
    fuzz_server: str, tmp_path: Path
) -> None:
    """``schemathesis run …/openapi.json --checks all``: every status, media type and body
    the server answers is in its OpenAPI contract, and a schema-valid body is accepted."""
    cli = Path(sys.executable).parent / "schemathesis"
    report = tmp_path / "report.xml"
    result = subprocess.run(
        [
            str(cli),
            "run",
            f"{fuzz_server}/openapi.json",
            "--checks",
            "all",
            "-H",
            f"Authorization: Bearer {TOKEN}",
            "--max-examples",
            "12",
            "--seed",
            "12",
            "--generation-deterministic",
            "--workers",
            "1",
            "--report",
            "junit",
            "--report-junit-path",
            str(report),
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "NO_COLOR": "1"},
        cwd=tmp_path,  # its run database (.schemathesis/) stays out of the repository
    )
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]
