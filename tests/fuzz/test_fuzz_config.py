"""Fuzzed rig configs: load_config raises ConfigError naming the file (and the line or field), or
returns a config whose every float is finite and whose rig name is a valid key chunk; never hangs."""

from __future__ import annotations

import time

import pytest
import yaml
from fuzzhelp import fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.config import RigConfig, dump_config, load_config
from spinemotion.errors import ConfigError

SEEDS = fuzzing.seeds("config")

# (section, field) pairs of every float-valued field, to put any float where a float belongs
FLOAT_FIELDS = [(section, name) for section, model in RigConfig.model_fields.items()
                if hasattr(model.annotation, "model_fields")
                for name, info in model.annotation.model_fields.items()
                if info.annotation in (float, tuple[float, float, float], tuple[float, float])]


@fuzz_settings(200)
@given(st.binary(max_size=400))
def test_config_random_bytes(data: bytes) -> None:
    run("config", data)


@fuzz_settings(300)
@given(mutated(SEEDS))
def test_config_mutated_files(data: bytes) -> None:
    run("config", data)


YAML_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), nasty_floats(), st.text(max_size=12)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


@fuzz_settings(300)
@given(st.sampled_from(FLOAT_FIELDS), YAML_VALUES)
def test_config_any_value_in_a_float_field(where: tuple[str, str], value: object) -> None:
    section, name = where
    run("config", yaml.safe_dump({section: {name: value}}).encode())


@fuzz_settings(150)
@given(st.dictionaries(st.sampled_from(sorted(RigConfig.model_fields)), YAML_VALUES, max_size=3))
def test_config_any_structure(doc: dict) -> None:
    run("config", yaml.safe_dump(doc).encode())


def _load(tmp_path, text: str | bytes):
    path = tmp_path / "rig.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return load_config(path)


def test_regression_non_utf8_config(tmp_path) -> None:
    """Bug: a config that is not UTF-8 escaped load_config as UnicodeDecodeError."""
    with pytest.raises(ConfigError, match=r"rig\.yaml.*not UTF-8"):
        _load(tmp_path, b"rig: be\xaanch\n")


def test_regression_nan_and_inf_values_are_refused(tmp_path) -> None:
    """Bug: `.inf` and `.nan` passed every float field: a contact force limit of .inf disabled it."""
    with pytest.raises(ConfigError, match=r"rig\.yaml:2: safety\.max_contact_force"):
        _load(tmp_path, "safety:\n  max_contact_force: .inf\n")
    with pytest.raises(ConfigError, match=r"us\.spacing\.0"):
        _load(tmp_path, "us:\n  spacing: [.nan, 0.0001]\n")


def test_regression_deeply_nested_yaml(tmp_path) -> None:
    """Bug: 5000 nested brackets raised RecursionError from the YAML composer."""
    with pytest.raises(ConfigError, match="nested too deeply"):
        _load(tmp_path, "[" * 5000 + "]" * 5000)


def test_regression_yaml_aliases_cannot_blow_up(tmp_path) -> None:
    """Bug: a few hundred bytes of nested aliases ('billion laughs') took tens of seconds (10^8 items
    validated and repeated in the error). Aliases are refused; anchors alone are harmless."""
    text = "a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n"
    for i in range(1, 9):
        text += f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n"
    start = time.monotonic()
    with pytest.raises(ConfigError, match=r"rig\.yaml:2.*alias"):
        _load(tmp_path, text)
    assert time.monotonic() - start < 2.0


def test_regression_nul_in_a_path(tmp_path) -> None:
    """Bug: a NUL byte in a calibration path escaped as ValueError ("embedded null byte")."""
    with pytest.raises(ConfigError, match=r"calibration\.T_F_U"):
        _load(tmp_path, 'calibration:\n  T_F_U: "a\\0b.json"\n')


def test_huge_config_file_is_refused_before_parsing(tmp_path) -> None:
    with pytest.raises(ConfigError, match="larger than"):
        _load(tmp_path, "# " + "x" * (2 << 20) + "\n")


def test_error_lists_are_bounded(tmp_path) -> None:
    """Thousands of bad items give a bounded message, not one line per item."""
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, "scan:\n  directions: [" + ", ".join(["up"] * 3000) + "]\n")
    assert len(str(err.value)) < 5000


def test_shipped_configs_still_load() -> None:
    for text in SEEDS:
        if text.startswith(b"# "):
            assert isinstance(yaml.safe_load(text), dict)
    assert load_config(None) == RigConfig()
    assert dump_config(RigConfig())
