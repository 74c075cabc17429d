"""The patient's events within a trial: one [[events]] list, checked with a sentence."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.core.config import ConfigError, config_from_dict
from controller.core.events import EventError, TrialEvent, load_events, parse_events


def test_a_file_of_events_is_read_in_time_order(tmp_path: Path) -> None:
    f = tmp_path / "ev.toml"
    f.write_text(
        '[[events]]\nat_s = 20\nkind = "walk"\n'
        '[[events]]\nat_s = 12.5\nkind = "stop"\n'
        '[[events]]\nat_s = 30\nkind = "speed"\nspeed_mps = 0.8\n'
    )
    events = load_events(f)
    assert [(e.at_s, e.kind) for e in events] == [(12.5, "stop"), (20.0, "walk"), (30.0, "speed")]
    assert events[2].speed_mps == pytest.approx(0.8)
    assert events[2].record() == {"at_s": 30.0, "kind": "speed", "speed_mps": 0.8}


@pytest.mark.parametrize(
    ("raw", "says"),
    [
        ([{"at_s": 1.0, "kind": "jump"}], "kind must be one of stop, walk, trip, speed"),
        ([{"at_s": -1.0, "kind": "stop"}], "at_s must be >= 0"),
        ([{"kind": "stop"}], "at_s is missing"),
        ([{"at_s": 1.0, "kind": "speed"}], "a speed event needs speed_mps > 0"),
        ([{"at_s": 1.0, "kind": "stop", "speed_mps": 1.0}], "speed_mps belongs to speed"),
        ([{"at_s": 1.0, "kind": "walk"}], "'walk' at 1.0 s, but the patient is walking"),
        (
            [{"at_s": 1.0, "kind": "stop"}, {"at_s": 2.0, "kind": "trip"}],
            "'trip' at 2.0 s while the patient stands",
        ),
        ([{"at_s": 1.0, "kind": "stop", "when": 3}], "unknown key(s) when; accepted"),
        ([{"at_s": "soon", "kind": "stop"}], "at_s must be a number"),
        (
            [{"at_s": 1.0, "kind": "trip"}, {"at_s": 1.0, "kind": "speed", "speed_mps": 1.0}],
            "two events at 1.0 s",
        ),  # fmt: skip
    ],
)
def test_a_bad_event_is_refused_with_a_sentence_naming_it(raw: list, says: str) -> None:
    with pytest.raises(EventError) as err:
        parse_events(raw)
    assert says in str(err.value)
    assert "events[" in str(err.value) or "events:" in str(err.value)


def test_a_missing_or_broken_file_says_so(tmp_path: Path) -> None:
    with pytest.raises(EventError, match="events file not found"):
        load_events(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[events]\n")
    with pytest.raises(EventError, match="is not valid TOML"):
        load_events(bad)


def test_the_config_takes_the_simulated_patients_events_and_refuses_bad_ones() -> None:
    cfg = config_from_dict({"sim": {"events": [{"at_s": 5.0, "kind": "stop"}]}})
    assert cfg.sim.trial_events() == (TrialEvent(5.0, "stop"),)
    with pytest.raises(ConfigError, match="'walk' at 5.0 s, but the patient is walking"):
        config_from_dict({"sim": {"events": [{"at_s": 5.0, "kind": "walk"}]}})


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("fade_out_s", 0.8, "at most 0.5 s"),
        ("reduced_scale", 1.5, "must be in [0, 1]"),
        ("still_range_deg", 0.0, "must be a positive number"),
        ("step_gap_factor", 1.0, "at least 1.2 strides"),
    ],
)
def test_assist_settings_out_of_range_are_refused(key: str, value: float, says: str) -> None:
    with pytest.raises(ConfigError, match=says.replace("[", r"\[").replace("]", r"\]")):
        config_from_dict({"assist": {key: value}})
