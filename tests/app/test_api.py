"""The API's contract without running trials: auth, validation, 404s, limits, downloads."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.server import create_app
from app.settings import Settings, load_or_create_token
from controller.core.config import load_config
from tests.app.conftest import TOKEN


@pytest.fixture
def client(tmp_path: Path, database_url: str) -> Iterator[TestClient]:
    data = tmp_path / "data"
    (data / "recordings").mkdir(parents=True)
    settings = Settings(data_dir=data, database_url=database_url, token=TOKEN, config=load_config())
    with TestClient(create_app(settings)) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        yield c


def test_every_route_but_health_needs_the_token(client: TestClient) -> None:
    anon = TestClient(client.app)
    assert anon.get("/api/health").status_code == 200
    spec = anon.get("/openapi.json").json()
    routes = [
        (m.upper(), path)
        for path, ops in spec["paths"].items()
        for m in ops
        if path != "/api/health"
    ]
    assert len(routes) >= 14
    for method, path in routes:
        url = path.replace("{subject_id}", "1").replace("{session_id}", "1")
        url = url.replace("{trial_id}", "1").replace("{recording_id}", "1")
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
            r = anon.request(method, url, headers=headers, json={})
            assert r.status_code == 401, (method, url, headers, r.status_code)


def test_subject_codes_are_validated_and_unique(client: TestClient) -> None:
    r = client.post("/api/subjects", json={"code": "P_01-a"})
    assert r.status_code == 201 and r.json()["code"] == "P_01-a"
    assert client.post("/api/subjects", json={"code": "P_01-a"}).status_code == 409
    for bad in ("", "x" * 33, "Jane Doe", "a/b", 7):
        r = client.post("/api/subjects", json={"code": bad})
        assert r.status_code == 422 and "code" in r.json()["detail"]
    r = client.post("/api/subjects", json={"code": "ok", "name": "Jane"})
    assert r.status_code == 422 and "name" in r.json()["detail"]
    assert [s["code"] for s in client.get("/api/subjects").json()] == ["P_01-a"]


def test_a_code_differing_only_in_case_or_width_is_409_naming_the_existing(
    client: TestClient,
) -> None:
    assert client.post("/api/subjects", json={"code": "P01"}).status_code == 201
    for twin in ("p01", "\uff30\uff10\uff11", "\uff50\uff10\uff11"):  # p01, Ｐ０１, ｐ０１
        r = client.post("/api/subjects", json={"code": twin})
        assert r.status_code == 409, (twin, r.status_code, r.text)
        assert "'P01' already exists" in r.json()["detail"], r.json()
    # A full-width code no other code resembles is stored as the code it looks like.
    r = client.post("/api/subjects", json={"code": "\uff31\uff17"})  # Ｑ７
    assert r.status_code == 201 and r.json()["code"] == "Q7"
    assert [s["code"] for s in client.get("/api/subjects").json()] == ["P01", "Q7"]


def test_a_direction_check_below_the_physical_floor_is_422(client: TestClient) -> None:
    sid = client.post("/api/subjects", json={"code": "DIR-1"}).json()["id"]
    sess = client.post(f"/api/subjects/{sid}/sessions", json={}).json()["id"]
    for tiny in (1e-300, 0.05, 0.0):
        r = client.post(
            f"/api/sessions/{sess}/direction-check", json={"side": "left", "duration_s": tiny}
        )
        assert r.status_code == 422, (tiny, r.status_code, r.text)
        assert "duration_s" in r.json()["detail"], r.json()


def test_unknown_ids_are_404_and_bad_trial_bodies_name_the_field(client: TestClient) -> None:
    for url in (
        "/api/subjects/99",
        "/api/subjects/99/trials",
        "/api/subjects/99/buffer",
        "/api/sessions/99",
        "/api/trials/99",
        "/api/recordings/99/download",
        "/api/sessions/99/export",
        "/api/sessions/99/report.pdf",
        "/api/sessions/99/report.html",
    ):
        assert client.get(url).status_code == 404, url
    assert client.post("/api/subjects/99/sessions", json={}).status_code == 404
    sid = client.post("/api/subjects", json={"code": "S1"}).json()["id"]
    sess = client.post(f"/api/subjects/{sid}/sessions", json={"resume": False}).json()
    for body, field in (
        ({"task": "XX", "speed_mps": 1.0}, "task"),
        ({"task": "LG", "speed_mps": -1}, "speed_mps"),
        ({"task": "LG", "speed_mps": "fast"}, "speed_mps"),
        ({"task": "RA", "speed_mps": 1.2, "incline_deg": 5}, "speed_mps"),
        ({"task": "RA", "speed_mps": 0.8}, "incline_deg"),
        ({"task": "LG", "speed_mps": 0.8, "heel_strikes": "imu"}, "heel_strikes"),
        ({"speed_mps": 0.8}, "task"),
    ):
        r = client.post(f"/api/sessions/{sess['id']}/trials", json=body)
        assert r.status_code == 422 and field in r.json()["detail"], (body, r.text)
    assert client.post("/api/trials/99/stop").status_code == 404
    assert client.post(f"/api/sessions/{sess['id']}/close").status_code == 200
    assert client.post(f"/api/sessions/{sess['id']}/close").status_code == 409
    r = client.post(f"/api/sessions/{sess['id']}/trials", json={"task": "LG", "speed_mps": 1.0})
    assert r.status_code == 409
    assert client.get(f"/api/subjects/{sid}/trials").json() == []


def test_oversized_and_malformed_bodies_are_refused(client: TestClient) -> None:
    r = client.post(
        "/api/subjects",
        content=b"{" + b" " * 100_000 + b"}",
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 413
    r = client.post(
        "/api/subjects", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422


def test_estop_without_a_trial_is_safe_and_status_lists_the_processes(client: TestClient) -> None:
    r = client.post("/api/estop")
    assert r.status_code == 200 and r.json()["trial"] is None
    st = client.get("/api/status").json()
    assert {"controller", "adaptation"} <= set(st["processes"])
    assert st["trial"] is None and not st["processes"]["controller"]["alive"]


def test_buffer_of_a_new_subject_is_empty(client: TestClient) -> None:
    sid = client.post("/api/subjects", json={"code": "S2"}).json()["id"]
    r = client.get(f"/api/subjects/{sid}/buffer").json()
    assert r["bins"] == 0 and r["per_side"] == {"left": 0, "right": 0} and r["snapshot_id"] is None


def test_generated_token_is_owner_only_and_stable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HIPEXO_TOKEN", raising=False)
    t1 = load_or_create_token(tmp_path)
    mode = stat.S_IMODE(os.stat(tmp_path / "hipexo.token").st_mode)
    assert mode == 0o600 and len(t1) >= 32
    assert load_or_create_token(tmp_path) == t1
    monkeypatch.setenv("HIPEXO_TOKEN", "from-env-0123456789-abcdefghijklmn")
    assert load_or_create_token(tmp_path) == "from-env-0123456789-abcdefghijklmn"


def test_openapi_documents_every_status_and_media_type(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]

    def codes(path: str, method: str) -> set[str]:
        return set(paths[path][method]["responses"])

    assert {"401", "404", "409", "422"} <= codes("/api/sessions/{session_id}/close", "post")
    assert {"401", "413", "422", "404"} <= codes("/api/subjects/{subject_id}/sessions", "post")
    assert {"401", "413", "422", "409"} <= codes("/api/subjects", "post")
    export = paths["/api/sessions/{session_id}/export"]["get"]["responses"]
    assert "application/zip" in export["200"]["content"] and "409" in export
    download = paths["/api/recordings/{recording_id}/download"]["get"]["responses"]
    assert "application/octet-stream" in download["200"]["content"]
    assert "404" in download


def test_trial_bodies_carry_the_per_task_limits_in_the_schema() -> None:
    from pydantic import TypeAdapter

    from app.api.schemas import trial_create_type
    from controller.core.config import ClinicConfig

    limits = ClinicConfig(ra_speed_mps=(0.5, 0.9), incline_limit_deg=8.0)
    schema = TypeAdapter(trial_create_type(limits)).json_schema()
    defs = schema["$defs"]
    assert schema["discriminator"]["propertyName"] == "task"
    ra = defs["TrialCreateRA"]["properties"]
    assert (ra["speed_mps"]["minimum"], ra["speed_mps"]["maximum"]) == (0.5, 0.9)
    assert (ra["incline_deg"]["exclusiveMinimum"], ra["incline_deg"]["maximum"]) == (0, 8.0)
    assert "incline_deg" in defs["TrialCreateRA"]["required"]
    lg = defs["TrialCreateLG"]["properties"]
    assert (lg["incline_deg"]["minimum"], lg["incline_deg"]["maximum"]) == (0, 0)
    assert lg["speed_mps"]["maximum"] == 1.4


def test_ramp_speed_outside_its_limits_names_the_field(client: TestClient) -> None:
    subject = client.post("/api/subjects", json={"code": "S-RAMP"}).json()
    sess = client.post(f"/api/subjects/{subject['id']}/sessions", json={}).json()
    r = client.post(
        f"/api/sessions/{sess['id']}/trials",
        json={"task": "RA", "speed_mps": 1.2, "incline_deg": 5},
    )
    assert r.status_code == 422
    assert r.json()["detail"].startswith("speed_mps: "), r.json()


def test_history_and_export_of_a_visit(client: TestClient) -> None:
    import io
    import json
    import zipfile

    subject = client.post("/api/subjects", json={"code": "S-HIST"}).json()
    sess = client.post(f"/api/subjects/{subject['id']}/sessions", json={}).json()
    hist = client.get(f"/api/subjects/{subject['id']}/history").json()
    assert [(v["id"], v["trials"]) for v in hist] == [(sess["id"], [])]
    r = client.get(f"/api/sessions/{sess['id']}/export")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert {"session.json", "foxglove-layout.json"} <= set(zf.namelist())
        assert json.loads(zf.read("session.json"))["session_id"] == sess["id"]
    assert client.post(f"/api/sessions/{sess['id']}/close").status_code == 200
    r = client.post(f"/api/sessions/{sess['id']}/close")
    assert r.status_code == 409 and "already closed" in r.json()["detail"]
    assert client.get("/api/subjects/999/history").status_code == 404


def test_data_written_by_the_server_is_owner_only(tmp_path: Path) -> None:
    data = tmp_path / "fresh"
    settings = Settings.build(data_dir=data, database_url=None)
    with TestClient(create_app(settings)) as c:
        c.headers["Authorization"] = f"Bearer {settings.token}"
        subject = c.post("/api/subjects", json={"code": "S-PERM"}).json()
        sess = c.post(f"/api/subjects/{subject['id']}/sessions", json={}).json()
        assert c.get(f"/api/sessions/{sess['id']}/export").status_code == 200
    assert stat.S_IMODE(data.stat().st_mode) == 0o700
    found = list(data.rglob("*"))
    assert any(p.suffix == ".zip" for p in found) and any(p.name == "hipexo.db" for p in found)
    for p in found:
        assert stat.S_IMODE(p.stat().st_mode) & 0o077 == 0, (p, oct(p.stat().st_mode))


def test_a_closed_visit_exports_and_reports(client: TestClient) -> None:
    import io
    import zipfile

    from pypdf import PdfReader

    sid = client.post("/api/subjects", json={"code": "HEMI-007"}).json()["id"]
    sess = client.post(f"/api/subjects/{sid}/sessions", json={"resume": False}).json()
    assert client.post(f"/api/sessions/{sess['id']}/close").status_code == 200
    r = client.get(f"/api/sessions/{sess['id']}/export")  # closed: still exported
    assert r.status_code == 200, r.text
    assert 'filename="HEMI-007_visit01.zip"' in r.headers["content-disposition"]
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert {"HEMI-007_visit01_report.pdf", "HEMI-007_visit01_report.html"} <= set(names)
    r = client.get(f"/api/sessions/{sess['id']}/report.pdf")
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    assert 'filename="HEMI-007_visit01_report.pdf"' in r.headers["content-disposition"]
    text = " ".join(PdfReader(io.BytesIO(r.content)).pages[0].extract_text().split())
    assert "HEMI-007, visit 1" in text and "No trials in this visit." in text
    assert "session close api" in text  # who acted: this client, through the API
    r = client.get(f"/api/sessions/{sess['id']}/report.html")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<h1>Visit report: HEMI-007, visit 1</h1>" in r.text
