"""Rig configs: the shipped ones load, and a bad one names file, line, field and expectation."""

from __future__ import annotations

from pathlib import Path

import pytest

from spinemotion.config import RigConfig, load_config
from spinemotion.errors import ConfigError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def test_defaults_in_code_are_the_mock_rig_on_loopback():
    config = load_config(None)
    assert config.rig == "mock"
    assert config.zenoh.hub.startswith("tcp/127.0.0.1:")
    assert config.zenoh.multicast_scouting is False


@pytest.mark.parametrize("name", ["mock.yaml", "lab.yaml"])
def test_shipped_configs_load(name):
    config = load_config(CONFIGS / name)
    assert isinstance(config, RigConfig)
    assert config.source == CONFIGS / name
    assert config.nodes, "a shipped rig config lists its nodes"


def test_lab_config_points_at_real_devices():
    lab = load_config(CONFIGS / "lab.yaml")
    assert lab.robot.controller_host == "172.31.1.147"
    assert lab.robot.fri_port == 30200
    assert (lab.ft.interface, lab.ft.channel) == ("socketcan", "can0")
    assert lab.us.url == "device:0"
    assert lab.tracker.url.startswith("/dev/")


def test_bad_value_names_file_line_field_and_expectation(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("rig: lab\nrobot:\n  controller_host: 10.0.0.2\n  fri_port: not-a-port\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    text = str(err.value)
    assert f"{path}:4" in text
    assert "robot.fri_port" in text
    assert "integer" in text
    assert "not-a-port" in text


def test_unknown_key_and_bad_yaml_are_errors(tmp_path):
    typo = tmp_path / "typo.yaml"
    typo.write_text("safety:\n  max_contact_forse: 10\n")
    with pytest.raises(ConfigError, match=r"typo.yaml:2: safety.max_contact_forse: Extra inputs"):
        load_config(typo)
    broken = tmp_path / "broken.yaml"
    broken.write_text("robot: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_multicast_can_interface_is_refused(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("ft:\n  interface: udp_multicast\n")
    with pytest.raises(ConfigError, match="udp_multicast is not allowed"):
        load_config(path)


def test_relative_calibration_paths_are_relative_to_the_config(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("calibration:\n  T_F_U: calib/probe.json\n")
    expected = (tmp_path / "calib" / "probe.json").resolve()
    assert load_config(path).calibration.T_F_U == expected
