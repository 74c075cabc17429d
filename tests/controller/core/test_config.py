"""Config loading: defaults, and errors that name the key and what is accepted."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.core.config import ConfigError, load_config


def test_shipped_config_loads_with_paper_values() -> None:
    cfg = load_config()
    assert cfg.adaptation.learning_rate == 5e-5
    assert cfg.adaptation.replay_k == 4
    assert cfg.adaptation.trigger_every_heel_strikes == 3
    assert cfg.control.rate_hz == 100.0
    assert cfg.control.supervisor_timeout_s == 0.5
    assert cfg.adaptation.max_update_age_s == 2.0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[control]\ntorque_limt_nm = 3\n", "torque_limt_nm"),
        ("[control]\ntorque_limit_nm = 30\n", "(0, 22]"),
        ("[estimator]\ndilations = [1, 2]\n", "receptive field"),
        ("[adaptation]\nreplay_k = 'four'\n", "must be an integer"),
        ("[adaptation]\nmethod = 'magic'\n", "no_replay"),
        ("device = [\n", "not valid TOML"),
        ("[storage]\ndatabase_busy_timeout_s = 0\n", "database_busy_timeout_s must be in (0, 600]"),
        ("[control]\nsupervisor_timeout_s = 0.01\n", "control.supervisor_timeout_s must be in"),
        ("[control]\nsupervisor_timeout_s = nan\n", "control.supervisor_timeout_s must be in"),
        ("[adaptation]\nmax_update_age_s = 0\n", "adaptation.max_update_age_s must be in"),
    ],
)
def test_bad_config_is_refused_with_the_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=None) as info:
        load_config(path)
    assert needle in str(info.value)


def test_hardware_sections_default_to_the_shipped_exoskeleton() -> None:
    cfg = load_config()
    assert cfg.device == "sim"
    assert cfg.can.bus_kwargs() == {"interface": "socketcan", "channel": "can0", "bitrate": 1000000}
    assert cfg.motors.ids == (1, 2) and cfg.motors.direction == (1.0, 1.0)
    assert cfg.motors.firmware_ranges().torque_max_nm == 18.0
    assert cfg.heel_strikes.source == "force_plate"
    assert (cfg.heel_strikes.left_id, cfg.heel_strikes.right_id) == (0x701, 0x702)


def test_lab_config_names_socketcand_and_kinematic_heel_strikes() -> None:
    cfg = load_config(Path(__file__).resolve().parents[3] / "configs" / "lab.toml")
    assert cfg.device == "can" and cfg.heel_strikes.source == "kinematic"
    assert cfg.can.bus_kwargs() == {
        "interface": "socketcand",
        "channel": "can0",
        "bitrate": 1000000,
        "host": "127.0.0.1",
        "port": 29536,
    }


def test_can_table_passes_unknown_keys_to_python_can(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        'device = "can"\n[can]\ninterface = "pcan"\nchannel = "PCAN_USBBUS1"\n'
        "bitrate = 500000\nfd = false\nstate = 'ACTIVE'\n"
    )
    cfg = load_config(path)
    assert cfg.can.options == {"fd": False, "state": "ACTIVE"}
    assert cfg.can.bus_kwargs()["bitrate"] == 500000


def test_a_firmware_table_from_config_sets_the_ranges(tmp_path: Path) -> None:
    from controller.hardware.exo import limits_from_config

    path = tmp_path / "c.toml"
    path.write_text(
        '[motors]\nfirmware = "newer"\ngear_ratio = 9.0\n'
        "[motors.ranges.newer]\nvelocity_max_rad_s = 25.0\ntorque_max_nm = 24.0\n"
    )
    limits = limits_from_config(load_config(path).motors)
    assert limits.velocity_max_rad_s == 25.0 and limits.torque_max_nm == 24.0
    assert limits.position_max_rad == 12.5  # unnamed fields keep the defaults


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('device = "pcan"\n', "sim, can"),
        ("[can]\nport = [1]\n", "can.port must be"),
        ("[can]\nbitrate = 0\n", "can.bitrate"),
        ("[motors]\nleft = 1\n", "accepted: direction"),
        ("[motors]\nright_id = 1\n", "must differ"),
        ("[motors]\nleft_id = 300\n", "1..255"),
        ("[motors]\ndirection = [1.0, 0.5]\n", "each 1.0 or -1.0"),
        ("[motors]\nfirmware = 'ak80-9-v9'\n", "[motors.ranges.ak80-9-v9]"),
        ("[motors]\nreply_timeout_s = 0.5\n", "(0, 0.05]"),
        ("[motors.ranges.x]\ntorque = 1.0\n", "accepted: kd_max_nm_s_per_rad"),
        ("[heel_strikes]\nsource = 'forceplate'\n", "force_plate, footswitch, kinematic"),
        ("[heel_strikes]\nleft_id = 2\n", "collides"),
        ("[heel_strikes]\nfootswitch_left_id = 0x702\n", "distinct"),
        ("[heel_strikes]\nright_id = 0x900\n", "0..0x7FF"),
        ("[heel_strikes]\nextra = 1\n", "extra"),
    ],
)
def test_bad_hardware_config_is_refused_with_the_key(
    tmp_path: Path, text: str, needle: str
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert needle in str(info.value)
