"""A simulated trial's recording: every message of every topic fits its channel's schema."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from app.cli import main
from controller.recording import topics
from controller.recording.recorder import TOPICS, Recorder, trial_metadata


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bool]:
    """A 10 s simulated trial; True when it ended without a fault (a host too busy to
    keep the loop's deadlines can end it early with a stall: still a whole recording)."""
    out = tmp_path_factory.mktemp("schema") / "t.mcap"
    args = ["trial", "--device", "sim", "--population", "hemiplegic", "--subject-seed", "2"]
    args += ["--task", "LG", "--speed", "1.0", "--duration", "10", "--out", str(out)]
    with redirect_stdout(io.StringIO()):
        rc = main(args)
    assert out.exists()
    return out, rc == 0


def test_every_recorded_message_fits_its_channels_schema(recording: tuple[Path, bool]) -> None:
    path, whole = recording
    counts = dict.fromkeys(TOPICS, 0)
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            declared = json.loads(schema.data)
            cls = TOPICS[channel.topic].message
            # The channel's schema is the one its message type declares.
            assert declared == topics.json_schema(cls)
            jsonschema.Draft202012Validator.check_schema(declared)
            payload = json.loads(message.data)
            jsonschema.validate(payload, declared, cls=jsonschema.Draft202012Validator)
            counts[channel.topic] += 1
    # The loop wrote every topic of a simulated trial (its log lines are optional; a
    # trial a stall ended early may have had no update yet).
    every_tick = ("/hip/angles", "/phase/estimate", "/torque/command", "/sim/truth")
    assert all(counts[t] > 0 for t in every_tick), counts
    if whole:
        assert all(counts[t] > 0 for t in TOPICS if t != "/log"), counts


def test_replayed_is_the_list_of_bin_keys_and_a_wrong_type_is_not_written(
    tmp_path: Path,
) -> None:
    update = topics.json_schema(topics.AdaptationUpdate)["properties"]["replayed"]
    assert update["type"] == "array" and update["items"] == {"type": "string"}
    meta = trial_metadata(subject_code="T", session_id=0, trial_id=0, config="{}")
    with Recorder(tmp_path / "t.mcap", meta) as rec:
        good = topics.AdaptationUpdate("left", 12.0, 3, ["1,0,2"], loss=0.1)
        rec.record(good.TOPIC, good.payload())
        rec.record(good.TOPIC, {**good.payload(), "replayed": 2})  # the old integer
        rec.record(topics.Log.TOPIC, {"level": "loud", "message": "x"})  # not an enum value
        rec.record(topics.HipAngles.TOPIC, {"left_deg": "1", "right_deg": 2.0})
    stats = rec.close()
    assert stats.messages[good.TOPIC] == 1 and stats.invalid == 3


def test_a_message_from_a_mapping_takes_its_declared_fields() -> None:
    stats = {"ticks": 5, "missed_deadlines": 0, "period_ms": 10.0, "compute_ms": None, "x": 1}
    msg = topics.LoopStats.of(stats)
    assert msg.payload() == {k: v for k, v in stats.items() if k != "x"}
    assert topics.check_payload(topics.LoopStats, msg.payload()) is None
    with pytest.raises(TypeError):
        topics.LoopStats.of({"ticks": 5})  # lacks the other required fields


#: foxglove.Log as Foxglove's schema reference states it
#: (https://docs.foxglove.dev/docs/visualization/message-schemas/log): the schema its Log
#: panel reads. Written out here, apart from the recorder's, so the two are compared.
FOXGLOVE_LOG = {
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
            "required": ["sec", "nsec"],
        },
        "level": {"enum": [0, 1, 2, 3, 4, 5]},  # UNKNOWN DEBUG INFO WARNING ERROR FATAL
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


def test_log_is_recorded_as_foxglove_log(tmp_path: Path) -> None:
    meta = trial_metadata(subject_code="T", session_id=0, trial_id=0, config="{}")
    with Recorder(tmp_path / "t.mcap", meta) as rec:
        t0 = rec.now_ns()
        rec.record("/log", {"level": "warning", "message": "short form", "source": "loop"}, t0)
        rec.record("/log", topics.Log.entry("error", "fault: x; torque zero", t0 + 1).payload())
        rec.record("/log", {"level": 9, "message": "no such level"})  # refused, not written
    assert rec.close().invalid == 1
    with (tmp_path / "t.mcap").open("rb") as f:
        logs = [
            (schema, json.loads(message.data), message.log_time)
            for schema, channel, message in make_reader(f).iter_messages()
            if channel.topic == "/log"
        ]
    assert len(logs) == 2
    for schema, payload, _ in logs:
        assert schema is not None and schema.name == "foxglove.Log"
        jsonschema.validate(payload, FOXGLOVE_LOG, cls=jsonschema.Draft202012Validator)
        jsonschema.validate(payload, json.loads(schema.data))
    (_, first, t_ns), (_, second, _) = logs
    assert first["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}  # its log time
    assert (first["level"], first["name"], first["message"]) == (3, "loop", "short form")
    assert (second["level"], second["name"]) == (4, "hipexo")
    assert [topics.log_level_name(p) for _, p, _ in logs] == ["warning", "error"]
    # A recording made before foxglove.Log (hipexo.Log: the level by name) reads the same.
    assert topics.log_level_name({"level": "critical", "message": "old"}) == "critical"


def test_a_trial_records_its_requested_and_reference_torque(
    recording: tuple[Path, bool],
) -> None:
    from app.settings import profiles_reference
    from controller.core.config import load_config
    from controller.recording.recorder import read_recording

    cfg = load_config()
    profile = profiles_reference(cfg)
    rec = read_recording(recording[0])
    phase = dict(rec["/phase/estimate"])
    truth = dict(rec["/sim/truth"])
    checked = 0
    for t, cmd in rec["/torque/command"]:
        if t not in phase:  # sent outside a tick (the stop's fade): it asks for zero
            assert (cmd["left_requested_nm"], cmd["right_requested_nm"]) == (0.0, 0.0)
            continue
        est = phase[t]
        want = profile("LG", 1.0, np.array([est["left_pct"], est["right_pct"]]))
        # Requested: the profile at the estimated phase, before the guard.
        assert [cmd["left_requested_nm"], cmd["right_requested_nm"]] == pytest.approx(want)
        # Commanded: through the guard, never past the limit.
        assert abs(cmd["left_nm"]) <= cfg.control.torque_limit_nm + 1e-9
        if t in truth:
            true = truth[t]
            ref = profile("LG", 1.0, np.array([true["left_phase_pct"], true["right_phase_pct"]]))
            assert [true["left_reference_nm"], true["right_reference_nm"]] == pytest.approx(ref)
            checked += 1
    assert checked > 500  # every tick of a 10 s trial has its truth
