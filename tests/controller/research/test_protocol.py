"""The paper's protocol: trial order, durations and the five forgetting-testing pairs."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.core.config import REPO_ROOT, ConfigError
from controller.research.protocol import PAIR_NAMES, load_protocol, pair_name

PROTOCOLS = REPO_ROOT / "configs" / "protocols"


def test_paper_protocol_is_six_and_a_half_hours_for_nine_subjects_and_two_methods() -> None:
    p = load_protocol("paper", PROTOCOLS)
    assert p.simulated_s() == 1300.0
    assert 9 * 2 * p.simulated_s() / 3600 == pytest.approx(6.5)
    case = p.case("LG slow")
    assert [t.phase for t in case] == ["personalization"] * 6 + ["forgetting"] + ["testing"] * 5
    assert case[6].duration_s == 300.0 and case[6].spec.name == "LG slow"
    assert "LG slow" not in [t.spec.name for t in case[7:]]
    assert case[0].segment.duration_s == 40.0  # 10 s stabilization + 30 s


def test_each_pair_gets_two_testing_trials_across_the_two_forgetting_cases() -> None:
    p = load_protocol("paper", PROTOCOLS)
    pairs: dict[str, int] = {}
    for forgetting in p.forgetting:
        for t in p.case(forgetting)[7:]:
            name = pair_name(p.tasks[forgetting], t.spec)
            pairs[name] = pairs.get(name, 0) + 1
    assert pairs == dict.fromkeys(PAIR_NAMES, 2)


def test_bad_protocol_files_are_refused_with_the_reason(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((PROTOCOLS / "paper.toml").read_text().replace('"RA slow"', '"RA brisk"'))
    with pytest.raises(ConfigError, match="RA brisk"):
        load_protocol(str(bad), PROTOCOLS)
    with pytest.raises(ConfigError, match="not found"):
        load_protocol("nope", PROTOCOLS)
    missing = tmp_path / "missing.toml"
    missing.write_text('name = "x"\n')
    with pytest.raises(ConfigError, match="missing key"):
        load_protocol(str(missing), PROTOCOLS)
