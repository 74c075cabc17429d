"""The belt speed and the simulated patient through the API: refused with a sentence."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.app.test_api import client  # noqa: F401  (the fixture)


def test_a_speed_change_needs_a_running_trial_and_a_valid_speed(client: TestClient) -> None:  # noqa: F811
    r = client.post("/api/trials/1/speed", json={"speed_mps": 1.0})
    assert r.status_code == 404
    r = client.post("/api/trials/1/speed", json={"speed_mps": -1.0})
    assert r.status_code == 422
    r = client.post("/api/trials/1/speed", json={"speed": 1.0})
    assert r.status_code == 422 and "speed_mps" in r.text


def test_the_simulated_patient_acts_only_in_a_running_trial(client: TestClient) -> None:  # noqa: F811
    r = client.post("/api/sim/patient", json={"action": "stop"})
    assert r.status_code == 409
    assert "no trial is running" in r.json()["detail"]
    r = client.post("/api/sim/patient", json={"action": "fly"})
    assert r.status_code == 422
