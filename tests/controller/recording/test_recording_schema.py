"""A simulated trial's recording: every message of every topic fits its channel's schema."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout
from pathlib import Path

import jsonschema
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
