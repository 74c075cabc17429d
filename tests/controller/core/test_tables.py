"""One table per list: every choice the config, the database, the API and the CLI offer
derives from controller.core.tables (heel-strike sources, devices) or controller.core.tasks."""

from __future__ import annotations

import argparse
from dataclasses import replace

import pytest

from app.cli import build_parser
from app.db.models import HEEL_STRIKE_SOURCES
from controller.core.config import Config, ConfigError, HeelStrikesConfig, validate
from controller.core.tables import (
    DEVICE_NAMES,
    EVALUATION_HEEL_STRIKE_NAMES,
    HEEL_STRIKE_CONFIG_NAMES,
    HEEL_STRIKE_NAMES,
    HeelStrikeSource,
)
from controller.core.tasks import TASK_NAMES
from controller.hardware.sensors import SensorIds


def _choices(command: str, flag: str) -> tuple[str, ...] | None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    action = next(a for a in sub.choices[command]._actions if flag in a.option_strings)
    return None if action.choices is None else tuple(action.choices)


def test_both_spellings_parse_to_one_canonical_source() -> None:
    for source in HeelStrikeSource:
        assert HeelStrikeSource.parse(source.value) is source
        assert HeelStrikeSource.parse(source.config_name) is source
    assert HeelStrikeSource.FORCE_PLATE.value == "force-plate"
    assert HeelStrikeSource.FORCE_PLATE.config_name == "force_plate"
    with pytest.raises(ValueError, match="force-plate, footswitch, kinematic"):
        HeelStrikeSource.parse("imu")


def test_every_heel_strike_list_derives_from_the_enum() -> None:
    assert HEEL_STRIKE_NAMES == ("force-plate", "footswitch", "kinematic")
    assert HEEL_STRIKE_CONFIG_NAMES == ("force_plate", "footswitch", "kinematic")
    assert (*HEEL_STRIKE_NAMES, "kinematic-calibrated") == EVALUATION_HEEL_STRIKE_NAMES
    # The database stores the canonical spelling (and still accepts its old extra value).
    assert (*HEEL_STRIKE_NAMES, "simulation") == HEEL_STRIKE_SOURCES
    assert _choices("trial", "--heel-strikes") == HEEL_STRIKE_NAMES
    assert _choices("evaluate", "--heel-strikes") == EVALUATION_HEEL_STRIKE_NAMES
    assert _choices("sweep", "--heel-strikes") == EVALUATION_HEEL_STRIKE_NAMES


def test_the_config_takes_the_toml_spelling_and_the_sensors_either() -> None:
    for name in HEEL_STRIKE_CONFIG_NAMES:
        validate(Config(heel_strikes=HeelStrikesConfig(source=name)))
    with pytest.raises(ConfigError, match="force_plate, footswitch, kinematic"):
        validate(Config(heel_strikes=HeelStrikesConfig(source="imu")))
    assert SensorIds(source="force_plate").source is HeelStrikeSource.FORCE_PLATE
    assert SensorIds(source="force-plate").source is HeelStrikeSource.FORCE_PLATE
    with pytest.raises(ValueError):
        SensorIds(source="imu")


def test_the_api_offers_the_enum_as_its_heel_strike_choices() -> None:
    from app.api.schemas import trial_create_models
    from controller.core.config import ClinicConfig

    for model in trial_create_models(ClinicConfig()):
        field = model.model_json_schema()["properties"]["heel_strikes"]
        assert field["anyOf"][0]["enum"] == list(HEEL_STRIKE_NAMES)


def test_devices_and_tasks_come_from_their_tables() -> None:
    assert DEVICE_NAMES == ("sim", "can")
    assert _choices("trial", "--device") == DEVICE_NAMES
    assert _choices("trial", "--task") == TASK_NAMES
    for name in DEVICE_NAMES:
        validate(Config(device=name))
    with pytest.raises(ConfigError, match="sim, can"):
        validate(Config(device="usb"))


def test_every_task_has_its_clinic_limits_and_its_torque_profile() -> None:
    from dataclasses import fields

    from controller.control.torque import TASK_SCALES, build_profiles
    from controller.core.config import ClinicConfig

    names = {f.name for f in fields(ClinicConfig)}
    for task in TASK_NAMES:
        assert ClinicConfig.speed_field(task) in names
    assert set(TASK_SCALES) == set(TASK_NAMES)
    assert tuple(build_profiles()) == TASK_NAMES
    with pytest.raises(ValueError, match="LG, RA, RD"):
        ClinicConfig().speed_limits("XX")


def test_the_replay_registry_is_the_one_list_of_methods() -> None:
    from controller.adaptation import adapter as adaptation
    from controller.adaptation.replay import METHODS, REPLAY_METHODS
    from controller.adaptation.replay.manifold_replay import ManifoldReplay
    from controller.research import evaluation

    # The seed indices are the methods' places in the tuple they replaced: every seeded
    # result (evaluation, sweep) stays what it was.
    seeds = {name: cls.seed_index for name, cls in REPLAY_METHODS.items()}
    assert seeds == {
        "no_replay": 0,
        "manifold_replay": 1,
        "random_replay": 2,
        "task_label_replay": 3,
        "no_replay_matched": 4,
        "oracle_replay": 5,
        "manifold_ridge": 6,
    }
    assert tuple(seeds) == METHODS == adaptation.METHODS
    assert evaluation.EVAL_METHODS[: len(METHODS)] == METHODS
    assert REPLAY_METHODS["manifold_replay"] is ManifoldReplay
    with pytest.raises(ConfigError, match=", ".join(METHODS)):
        validate(Config(adaptation=replace(Config().adaptation, method="replay_all")))
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    help_text = next(
        a.help for a in sub.choices["evaluate"]._actions if "--methods" in a.option_strings
    )
    assert help_text == ", ".join(METHODS)


def test_a_method_is_registered_once_with_its_own_seed_index() -> None:
    from controller.adaptation.replay import REPLAY_METHODS, ReplayStrategy, register

    class Twin(ReplayStrategy):
        name = "manifold_replay"
        seed_index = 99

    class SameSeed(ReplayStrategy):
        name = "new_replay"
        seed_index = 1

    with pytest.raises(ValueError, match="registered twice"):
        register(Twin)
    with pytest.raises(ValueError, match="'manifold_replay''s"):
        register(SameSeed)
    assert "new_replay" not in REPLAY_METHODS


def test_the_adapter_seeds_its_generator_with_the_methods_seed_index() -> None:
    import numpy as np

    from controller.adaptation.adapter import SideAdapter
    from controller.adaptation.replay import REPLAY_METHODS
    from controller.core.config import AdaptationConfig

    cfg = AdaptationConfig(seed=11)
    for name, cls in REPLAY_METHODS.items():
        ad = SideAdapter(cfg, np.zeros((2, 4)), np.zeros(2), method=name, side=1)
        want = np.random.default_rng([11, 1, cls.seed_index]).integers(0, 2**32, 4)
        assert (ad.rng.integers(0, 2**32, 4) == want).all()
    with pytest.raises(ValueError, match="method must be one of no_replay, manifold_replay"):
        SideAdapter(cfg, np.zeros((2, 4)), np.zeros(2), method="replay_all")


def test_the_history_row_is_declared_once() -> None:
    from dataclasses import asdict, fields

    from app.api.schemas import VisitTrial
    from app.clinic.visits import TrialRow

    names = [f.name for f in fields(TrialRow)]
    assert list(VisitTrial.model_fields) == names
    schema = VisitTrial.model_json_schema()
    assert schema["required"] == names and schema["description"] == TrialRow.__doc__
    assert "walking time" in schema["properties"]["duration_s"]["description"]
    row = TrialRow(
        id=1,
        session_id=2,
        task="RA",
        speed_mps=0.8,
        incline_deg=5.0,
        state="completed",
        started_at="2026-01-01 10:00",
        duration_s=60.0,
        updates=3,
        phase_rmse_pct=None,
        torque_rmse_nm=None,
        recording_id=None,
        fault=None,
    )
    body = VisitTrial.model_validate(asdict(row)).model_dump(mode="json")
    assert body == {**asdict(row), "kind": "assisted"}


def test_the_tables_and_the_registry_load_no_numpy() -> None:
    """The CLI builds its choices and help from them, so they stay light to import."""
    import subprocess
    import sys

    code = (
        "import sys, app.cli; app.cli.build_parser(); "
        "assert 'numpy' not in sys.modules, 'numpy imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
