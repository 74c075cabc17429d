"""One table per list: every choice the config, the database, the API and the CLI offer
derives from controller.tables (heel-strike sources, devices) or controller.tasks."""

from __future__ import annotations

import argparse

import pytest

from app.cli import build_parser
from app.db.models import HEEL_STRIKE_SOURCES
from controller.config import Config, ConfigError, HeelStrikesConfig, validate
from controller.hardware.sensors import SensorIds
from controller.tables import (
    DEVICE_NAMES,
    EVALUATION_HEEL_STRIKE_NAMES,
    HEEL_STRIKE_CONFIG_NAMES,
    HEEL_STRIKE_NAMES,
    HeelStrikeSource,
)
from controller.tasks import TASK_NAMES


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
    from controller.config import ClinicConfig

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

    from controller.config import ClinicConfig
    from controller.torque import TASK_SCALES, build_profiles

    names = {f.name for f in fields(ClinicConfig)}
    for task in TASK_NAMES:
        assert ClinicConfig.speed_field(task) in names
    assert set(TASK_SCALES) == set(TASK_NAMES)
    assert tuple(build_profiles()) == TASK_NAMES
    with pytest.raises(ValueError, match="LG, RA, RD"):
        ClinicConfig().speed_limits("XX")
