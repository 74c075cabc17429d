"""Tests of the trial recorder and of recording recovery (issue 4 part 6, issue 8 part 3)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from controller.recording import topics
from controller.recording.recorder import (
    METADATA_KEYS,
    TOPICS,
    Recorder,
    RecordingStats,
    count_messages,
    part_path,
    read_metadata,
    read_recording,
    recover,
    trial_metadata,
)

REPO_ROOT = Path(__file__).resolve().parents[3]

# (topic, log_time, raw JSON bytes), in file order.
Raw = list[tuple[str, int, bytes]]


def _metadata() -> dict[str, str]:
    return trial_metadata(
        subject_code="S07",
        session_id=3,
        trial_id=12,
        config={"control": {"rate_hz": 100.0}, "device": "sim"},
        software_version="0.1.0-test",
    )


def _tick_payloads(tick: int) -> list[tuple[str, dict[str, Any]]]:
    """What a 100 Hz loop (plus the adaptation side) might record on one tick."""
    phase = (tick % 110) / 110 * 100
    out: list[tuple[str, dict[str, Any]]] = [
        ("/hip/angles", {"left_deg": 20 * math.sin(tick / 17), "right_deg": -5.0 + tick % 7}),
        ("/phase/estimate", {"left_pct": phase, "right_pct": (phase + 50) % 100}),
        ("/torque/command", {"left_nm": 0.01 * tick, "right_nm": -0.01 * tick}),
        ("/sim/truth", {"left_phase_pct": phase, "right_phase_pct": 100 - phase, "cycle": tick}),
    ]
    if tick % 110 == 0:
        out.append(("/gait/events", {"side": "left", "kind": "heel_strike", "source": "sim"}))
    if tick % 50 == 0:
        out.append(
            (
                "/loop/stats",
                {"ticks": tick, "missed_deadlines": 0, "period_ms": 10.0, "compute_ms": 1.2},
            )
        )
    if tick % 330 == 0:
        out.append(
            (
                "/adaptation/update",
                {
                    "side": "right",
                    "latency_ms": 12.5,
                    "bins": 4,
                    "replayed": ["1,-2,3", "0,0,3"],
                    "loss": 0.01,
                },
            )
        )
        out.append(
            (
                "/replay/bins",
                {
                    "side": "right",
                    "bins": [
                        {"key": [1, -2, 3], "latent": [0.5, -1.25, 1.1], "rmse_pct": 4.5},
                        {"key": [0, 0, 3], "latent": [0.1, 0.2, 1.2], "rmse_pct": 7.0},
                    ],
                },
            )
        )
        out.append(("/log", {"level": "info", "message": f"update at tick {tick}"}))
    return out


def _write_trial(
    path: Path, ticks: int = 800, **recorder_kwargs: Any
) -> tuple[RecordingStats, dict[str, list[tuple[int, dict[str, Any]]]]]:
    """Record ``ticks`` ticks with explicit, strictly increasing log times."""
    expected: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    t0 = time.time_ns()
    with Recorder(path, _metadata(), **recorder_kwargs) as rec:
        n = 0
        for tick in range(ticks):
            for topic, payload in _tick_payloads(tick):
                log_time = t0 + tick * 10_000_000 + n  # + n: unique, increasing
                n += 1
                assert rec.record(topic, payload, log_time_ns=log_time)
                if topic == "/log":  # given the short way, written as foxglove.Log
                    payload = dict(topics.upgrade_log(payload, log_time))
                expected.setdefault(topic, []).append((log_time, payload))
    return rec.close(), expected


def _raw_messages(path: Path) -> Raw:
    with open(path, "rb") as file:
        return [
            (channel.topic, message.log_time, message.data)
            for _s, channel, message in make_reader(file).iter_messages(log_time_order=False)
        ]


@pytest.fixture(scope="module")
def trial_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished recording of a few thousand messages in many small chunks."""
    path = tmp_path_factory.mktemp("trial") / "trial.mcap"
    stats, _ = _write_trial(path, chunk_size=4096, compression="zstd")
    assert stats.total_messages > 3000
    return path


# --------------------------------------------------------------------------- writing


def test_trial_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "rec" / "t.mcap"  # parent created by the recorder
    stats, expected = _write_trial(path)

    assert stats.path == path and path.exists() and not part_path(path).exists()
    assert stats.dropped == 0 and stats.invalid == 0
    assert stats.bytes == path.stat().st_size
    assert stats.messages == {topic: len(expected.get(topic, [])) for topic in TOPICS}
    assert stats.total_messages > 3000

    recording = read_recording(path)
    assert set(recording) == set(TOPICS)  # every channel, even empty ones
    for topic in TOPICS:
        got = recording[topic]
        want = expected.get(topic, [])
        assert [t for t, _ in got] == [t for t, _ in want]
        for (_, got_payload), (_, want_payload) in zip(got, want, strict=True):
            assert got_payload == want_payload  # Python floats survive JSON exactly
    assert count_messages(path) == stats.total_messages == sum(map(len, recording.values()))


def test_channels_are_json_with_json_schemas(trial_file: Path) -> None:
    with open(trial_file, "rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None
        topics = {channel.topic: channel for channel in summary.channels.values()}
        assert set(topics) == set(TOPICS)
        for topic, channel in topics.items():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert schema.name == TOPICS[topic].schema_name
            parsed = json.loads(schema.data)
            assert parsed["type"] == "object"
            assert set(parsed["required"]) <= set(parsed["properties"])
        for _s, channel, message in reader.iter_messages():
            payload = json.loads(message.data)
            assert set(TOPICS[channel.topic].required) <= set(payload)
            assert message.publish_time == message.log_time


def test_default_log_times_are_monotonic_unix_ns(tmp_path: Path) -> None:
    before = time.time_ns()
    with Recorder(tmp_path / "t.mcap", _metadata()) as rec:
        for i in range(500):
            rec.record("/hip/angles", {"left_deg": float(i), "right_deg": 0.0})
            rec.record("/torque/command", {"left_nm": 0.0, "right_nm": float(i)})
    after = time.time_ns()
    messages = _raw_messages(tmp_path / "t.mcap")
    times = [t for _, t, _ in messages]
    assert len(times) == 1000
    assert all(a <= b for a, b in zip(times, times[1:], strict=False))
    # Unix epoch ns close to the wall clock (1 s slack for a clock step during the test).
    assert before - 1e9 <= times[0] and times[-1] <= after + 1e9


def test_metadata_round_trip(tmp_path: Path) -> None:
    metadata = {**_metadata(), "task": "LG", "population": "hemiplegic"}
    with Recorder(tmp_path / "t.mcap", metadata) as rec:
        rec.record("/log", {"level": "info", "message": "hello"})
    assert read_metadata(tmp_path / "t.mcap") == metadata
    assert json.loads(metadata["config"]) == {"control": {"rate_hz": 100.0}, "device": "sim"}
    assert set(METADATA_KEYS) <= set(metadata)


def test_metadata_must_name_the_trial(tmp_path: Path) -> None:
    incomplete = {k: v for k, v in _metadata().items() if k != "subject_code"}
    with pytest.raises(ValueError, match="subject_code"):
        Recorder(tmp_path / "t.mcap", incomplete)
    with pytest.raises(TypeError):
        Recorder(tmp_path / "t.mcap", {**_metadata(), "seed": 3})  # type: ignore[dict-item]


def test_non_finite_floats_become_null(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with Recorder(path, _metadata()) as rec:
        rec.record("/hip/angles", {"left_deg": math.nan, "right_deg": math.inf})
        rec.record(
            "/replay/bins",
            {
                "side": "left",
                "bins": [
                    {"key": (1, 2, 3), "latent": [-math.inf, 1.0, math.nan], "rmse_pct": math.nan}
                ],
            },
        )
    recording = read_recording(path)
    assert recording["/hip/angles"][0][1] == {"left_deg": None, "right_deg": None}
    (bin_,) = recording["/replay/bins"][0][1]["bins"]
    assert bin_ == {"key": [1, 2, 3], "latent": [None, 1.0, None], "rmse_pct": None}
    with open(path, "rb") as file:
        for _s, _c, message in make_reader(file).iter_messages():
            assert b"NaN" not in message.data and b"Infinity" not in message.data


def test_unknown_topic_is_refused_at_call_time(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "t.mcap", _metadata())
    with pytest.raises(ValueError, match=r"/hip/angles"):
        rec.record("/hip/angle", {"left_deg": 1.0, "right_deg": 2.0})


def test_bad_payloads_are_counted_not_written(tmp_path: Path) -> None:
    with Recorder(tmp_path / "t.mcap", _metadata()) as rec:
        rec.record("/hip/angles", {"left_deg": 1.0})  # lacks right_deg
        rec.record("/log", {"level": "info", "message": object()})  # not JSON
        rec.record("/log", [1, 2])  # type: ignore[arg-type]  # not a mapping
        rec.record("/log", {"level": "info", "message": "kept"})
    stats = rec.close()
    assert stats.invalid == 3
    assert stats.messages["/hip/angles"] == 0 and stats.messages["/log"] == 1
    ((t_ns, kept),) = read_recording(tmp_path / "t.mcap")["/log"]
    assert kept == {
        "timestamp": {"sec": t_ns // 10**9, "nsec": t_ns % 10**9},
        "level": 2,  # foxglove.LogLevel INFO
        "message": "kept",
        "name": "hipexo",
        "file": "",
        "line": 0,
    }


def test_full_queue_drops_instead_of_blocking(tmp_path: Path) -> None:
    # Not started: nothing drains the queue, so a blocking put would hang this test.
    rec = Recorder(tmp_path / "t.mcap", _metadata(), queue_size=3)
    accepted = [
        rec.record("/hip/angles", {"left_deg": float(i), "right_deg": 0.0}) for i in range(10)
    ]
    assert accepted == [True] * 3 + [False] * 7
    assert rec.dropped == 7 and rec.queued == 3

    stats = rec.close()  # closing an unstarted recorder still writes what was queued
    assert stats.dropped == 7
    assert stats.messages["/hip/angles"] == 3
    recording = read_recording(tmp_path / "t.mcap")
    assert [p["left_deg"] for _, p in recording["/hip/angles"]] == [0.0, 1.0, 2.0]
    # The file says that it has gaps.
    assert "dropped 7" in recording["/log"][0][1]["message"]


def test_record_never_uses_a_blocking_put(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorder(tmp_path / "t.mcap", _metadata(), queue_size=2)
    real_put = rec._queue.put

    def guarded_put(item: Any, block: bool = True, timeout: float | None = None) -> None:
        assert block is False, "record() must never wait on the queue"
        real_put(item, block, timeout)

    monkeypatch.setattr(rec._queue, "put", guarded_put)
    for _ in range(5):
        rec.record("/log", {"level": "info", "message": "x"})
    assert rec.dropped == 3
    monkeypatch.undo()
    assert rec.close().messages["/log"] == 2 + 1  # two kept, plus the drop notice


def test_stalled_writer_never_stalls_the_loop(tmp_path: Path) -> None:
    """The writer thread is stuck (a slow disk): record() keeps returning, and drops."""
    rec = Recorder(tmp_path / "t.mcap", _metadata(), queue_size=4)
    release = threading.Event()
    entered = threading.Event()
    real_handle = rec._handle

    def slow_handle(item: Any) -> None:
        if item is not None:
            entered.set()
            assert release.wait(5)
        real_handle(item)

    rec._handle = slow_handle  # type: ignore[method-assign]
    rec.start()
    rec.record("/log", {"level": "info", "message": "first"})
    assert entered.wait(5)  # the writer holds "first" and is stuck
    results = [rec.record("/log", {"level": "info", "message": str(i)}) for i in range(20)]
    assert results.count(True) == 4 and rec.dropped == 16
    release.set()
    stats = rec.close()
    assert stats.messages["/log"] == 1 + 4 + 1  # first, the queued four, the drop notice
    assert stats.dropped == 16


def test_records_after_close_are_dropped(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "t.mcap", _metadata()).start()
    rec.close()
    assert rec.record("/log", {"level": "info", "message": "late"}) is False
    assert rec.dropped == 1
    assert rec.close().path == tmp_path / "t.mcap"  # a second close is harmless


def test_part_file_until_finished(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    rec = Recorder(path, _metadata()).start()
    rec.record("/log", {"level": "info", "message": "x"})
    rec.flush()
    assert part_path(path) == tmp_path / "t.mcap.part"
    assert part_path(path).exists() and not path.exists()
    rec.close()
    assert path.exists() and not part_path(path).exists()


def test_an_unrecovered_part_file_is_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    part_path(path).write_bytes(b"interrupted")
    with pytest.raises(FileExistsError, match="recover"):
        Recorder(path, _metadata()).start()
    assert part_path(path).read_bytes() == b"interrupted"


def test_thread_safe_producers(tmp_path: Path) -> None:
    """The loop and an adaptation-result thread record at once; nothing is lost."""
    path = tmp_path / "t.mcap"
    with Recorder(path, _metadata()) as rec:

        def produce(side: str) -> None:
            for i in range(500):
                rec.record("/gait/events", {"side": side, "kind": f"k{i}"})

        threads = [threading.Thread(target=produce, args=(s,)) for s in ("left", "right")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert rec.close().messages["/gait/events"] == 1000
    with open(path, "rb") as file:
        sequences = [m.sequence for _s, _c, m in make_reader(file).iter_messages()]
    assert sorted(sequences) == list(range(1000))  # distinct per-channel sequence numbers


# --------------------------------------------------------------------------- recovery


def _assert_prefix(recovered: Path, original: Path) -> Raw:
    got = _raw_messages(recovered)
    want = _raw_messages(original)
    assert got == want[: len(got)]
    return got


@pytest.mark.parametrize("where", ["third", "two_thirds", "minus_10", "minus_1000"])
def test_recover_truncated_file(trial_file: Path, tmp_path: Path, where: str) -> None:
    data = trial_file.read_bytes()
    cut = {
        "third": len(data) // 3,
        "two_thirds": 2 * len(data) // 3,
        "minus_10": len(data) - 10,
        "minus_1000": len(data) - 1000,
    }[where]
    truncated = tmp_path / "t.mcap.part"
    truncated.write_bytes(data[:cut])

    report = recover(truncated)

    assert report.path_out == tmp_path / "t.mcap"  # the .part suffix is dropped
    assert truncated.exists()  # the input is left for the caller to remove
    assert not report.was_valid
    assert report.bytes_in == cut and 0 <= report.bytes_lost < cut
    got = _assert_prefix(report.path_out, trial_file)
    assert report.messages == dict(Counter(topic for topic, _, _ in got))
    assert report.total_messages == len(got) > 0
    assert read_metadata(report.path_out) == _metadata()
    recovery = read_metadata(report.path_out, "hipexo.recovery")
    assert recovery["bytes_lost"] == str(report.bytes_lost)
    total = len(_raw_messages(trial_file))
    if where in ("minus_10", "minus_1000"):  # the cut is in the summary: nothing lost
        assert report.data_complete and len(got) == total
    else:
        assert not report.data_complete and 0 < len(got) < total


def test_recover_at_every_kind_of_offset(trial_file: Path, tmp_path: Path) -> None:
    """Cuts through header, metadata, chunk headers, chunk bodies and summary all recover."""
    data = trial_file.read_bytes()
    want = _raw_messages(trial_file)
    previous = -1
    for cut in [*range(0, 300, 11), *range(300, len(data), len(data) // 25)]:
        src = tmp_path / "cut.mcap"
        src.write_bytes(data[:cut])
        report = recover(src, tmp_path / "out.mcap")
        got = _raw_messages(tmp_path / "out.mcap")
        assert got == want[: len(got)]
        assert report.total_messages == len(got)
        assert report.bytes_in == cut and report.bytes_lost <= cut
        assert len(got) >= previous  # a longer file never recovers less
        previous = len(got)


def test_recover_valid_file_is_a_copy(trial_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy.mcap"
    report = recover(trial_file, out)
    assert report.was_valid and report.bytes_lost == 0 and report.data_complete
    assert out.read_bytes() == trial_file.read_bytes()
    assert report.total_messages == len(_raw_messages(trial_file))
    in_place = tmp_path / "same.mcap"
    in_place.write_bytes(trial_file.read_bytes())
    assert recover(in_place).was_valid
    assert in_place.read_bytes() == trial_file.read_bytes()
    assert "already valid" in report.describe()


def test_recover_rejects_non_mcap(tmp_path: Path) -> None:
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP"):
        recover(bogus)
    assert list(tmp_path.iterdir()) == [bogus]


def test_recover_empty_file(tmp_path: Path) -> None:
    empty = tmp_path / "t.mcap.part"
    empty.write_bytes(b"")
    report = recover(empty)
    assert report.total_messages == 0 and not report.was_valid
    assert read_recording(report.path_out) == {}


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_recover_killed_writer(tmp_path: Path, compression: Any) -> None:
    """Copy the .part file while the writer runs (what a SIGKILL leaves), then recover it."""
    path = tmp_path / "t.mcap"
    rec = Recorder(path, _metadata(), compression=compression, chunk_size=2048).start()
    for tick in range(300):
        for topic, payload in _tick_payloads(tick):
            rec.record(topic, payload)
    rec.flush()  # everything so far is in whole chunks on disk
    snapshot1 = part_path(path).read_bytes()
    flushed = sum(rec.written.values())
    for tick in range(300, 400):
        for topic, payload in _tick_payloads(tick):
            rec.record(topic, payload)
    rec.flush()
    snapshot2 = part_path(path).read_bytes()
    rec.close()
    assert snapshot2.startswith(snapshot1)

    # Killed right after a flush: every flushed message comes back, none is lost.
    killed = tmp_path / "k1.mcap.part"
    killed.write_bytes(snapshot1)
    report = recover(killed)
    got = _assert_prefix(report.path_out, path)
    assert len(got) == flushed == report.total_messages
    assert report.bytes_lost == 0 and not report.data_complete

    # Killed while writing a chunk: a half-written chunk at the end.
    middle = len(snapshot1) + (len(snapshot2) - len(snapshot1)) // 2
    killed = tmp_path / "k2.mcap.part"
    killed.write_bytes(snapshot2[:middle])
    report = recover(killed)
    got = _assert_prefix(report.path_out, path)
    assert len(got) == report.total_messages >= flushed
    assert report.bytes_lost > 0
    if compression == "none":
        assert report.salvaged > 0  # whole messages of the cut chunk are kept


_KILLED_WRITER = """
import sys, time
from controller.recording.recorder import Recorder, trial_metadata
md = trial_metadata(subject_code="S", session_id=1, trial_id=1, config="{}", software_version="t")
rec = Recorder(sys.argv[1], md, flush_interval_s=0.05).start()
i = 0
while True:
    rec.record("/hip/angles", {"left_deg": float(i), "right_deg": 0.0})
    i += 1
    if i == 200:
        rec.flush()
        print("flushed", flush=True)
    time.sleep(0.0005)
"""


def test_recover_after_sigkill(tmp_path: Path) -> None:
    """A real writer process killed with SIGKILL leaves a .part file that recovers."""
    path = tmp_path / "t.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, env=env
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"flushed"
        time.sleep(0.2)  # a few more periodic flushes, and a kill at an arbitrary moment
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    assert not path.exists()
    report = recover(part_path(path))
    angles = [p["left_deg"] for _, p in read_recording(path)["/hip/angles"]]
    assert len(angles) >= 200 and angles == [float(i) for i in range(len(angles))]
    assert report.messages == {"/hip/angles": len(angles)}
    assert read_metadata(path)["subject_code"] == "S"


_FULL_DISK_WRITER = """
import resource, sys, time
from pathlib import Path
from controller.recording.recorder import Recorder, make_reserve, trial_metadata

out = Path(sys.argv[1])
make_reserve(out.parent, 256 * 1024)
# From here every file this process writes may grow to 300 kB: the disk is "full" there.
resource.setrlimit(resource.RLIMIT_FSIZE, (300 * 1024, resource.RLIM_INFINITY))
meta = trial_metadata(subject_code="S1", session_id=1, trial_id=1, config="{}")
rec = Recorder(out, meta, flush_interval_s=0.05, compression="none").start()
t0 = time.monotonic()
n = 0
while rec.failure is None and time.monotonic() - t0 < 20:
    rec.record("/hip/angles", {"left_deg": float(n), "right_deg": -float(n)})
    n += 1
    time.sleep(0.0005)
for k in range(50):  # what the loop records after the failure: its fade to zero
    rec.record("/torque/command", {"left_nm": 5.0 - 0.1 * k, "right_nm": 0.0})
stats = rec.close()
print(stats.failure)
print(n)
"""


def _write_in_a_process(script: str, out: Path) -> subprocess.CompletedProcess[str]:
    """Run a writer script in its own process (its RLIMIT_FSIZE must not bind the tests)."""
    done = subprocess.run(
        [sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return done


def test_a_write_failure_seals_the_recording_at_its_last_flush(tmp_path: Path) -> None:
    out = tmp_path / "full.mcap"
    done = _write_in_a_process(_FULL_DISK_WRITER, out)
    failure, sent = done.stdout.split("\n")[:2]
    assert "File too large" in failure  # EFBIG: what a full disk is to this file
    assert out.exists() and not part_path(out).exists()
    assert not (tmp_path / ".hipexo-reserve").exists()  # released for what follows
    topics = read_recording(out)
    angles = [p["left_deg"] for _, p in topics["/hip/angles"]]
    # Every message up to the last flush is there, in order; the failed chunk's are lost,
    # and what was queued after the failure follows the cut where it fits (this file is
    # at its size limit: a released reserve does not help here).
    assert 1000 < len(angles) < int(sent)
    assert angles == sorted(set(angles)) and angles[:1000] == [float(i) for i in range(1000)]
    fade = [p["left_nm"] for _, p in topics.get("/torque/command", [])]
    assert fade in ([], pytest.approx([5.0 - 0.1 * k for k in range(50)]))
    assert out.stat().st_size <= 300 * 1024
    with pytest.raises(FileExistsError, match="never overwritten"):
        Recorder(out, _metadata()).start()


_NO_ROOM_FOR_THE_SEAL = """
import resource, sys
from pathlib import Path
from controller.recording.recorder import Recorder, trial_metadata

out = Path(sys.argv[1])
meta = trial_metadata(subject_code="S1", session_id=1, trial_id=1, config="{}")
rec = Recorder(out, meta, flush_interval_s=60.0, compression="none").start()
for n in range(200):
    rec.record("/hip/angles", {"left_deg": float(n), "right_deg": 0.0})
rec.flush()
for n in range(200, 400):
    rec.record("/hip/angles", {"left_deg": float(n), "right_deg": 0.0})
rec.flush()
# From here the file may grow by 100 bytes: less than a seal needs past the last flush.
resource.setrlimit(resource.RLIMIT_FSIZE, (rec._flushed_offset + 100, resource.RLIM_INFINITY))
for n in range(400, 600):
    rec.record("/hip/angles", {"left_deg": float(n), "right_deg": 0.0})
try:
    rec.flush()
except Exception:
    pass
stats = rec.close()
print(stats.failure)
"""


def test_a_seal_that_does_not_fit_after_the_last_flush_goes_one_flush_earlier(
    tmp_path: Path,
) -> None:
    """The last flush ended within a seal's few hundred bytes of the file's size limit
    (seen once in CI under RLIMIT_FSIZE, a per-file limit a released reserve cannot
    help): the recording is sealed at the flush before, not left as a ``.part``."""
    out = tmp_path / "tight.mcap"
    done = _write_in_a_process(_NO_ROOM_FOR_THE_SEAL, out)
    assert "File too large" in done.stdout
    assert out.exists() and not part_path(out).exists()
    angles = [p["left_deg"] for _, p in read_recording(out)["/hip/angles"]]
    assert angles == [float(i) for i in range(200)]  # up to the flush before the last
