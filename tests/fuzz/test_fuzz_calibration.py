"""Fuzzed calibration files (JSON with a 4x4 `T` in metres), read by fusion's and perception's loaders:
ConfigError naming the file, or a rigid transform whose translation is in metres."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzzhelp import fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from spinemotion import fuzzing
from spinemotion.errors import ConfigError
from spinemotion.fusion.calibration import load_transform
from spinemotion.perception.pipeline import load_transform as perception_load_transform

SEEDS = fuzzing.seeds("calibration")


@fuzz_settings(200)
@given(st.binary(max_size=300))
def test_calibration_random_bytes(data: bytes) -> None:
    run("calibration", data)


@fuzz_settings(300)
@given(mutated(SEEDS))
def test_calibration_mutated_files(data: bytes) -> None:
    run("calibration", data)


@fuzz_settings(300)
@given(st.lists(st.lists(st.one_of(nasty_floats(), st.integers(-10**400, 10**400), st.text(max_size=3),
                                   st.none()), min_size=0, max_size=5), min_size=0, max_size=5))
def test_calibration_any_matrix(rows: list[list[object]]) -> None:
    run("calibration", json.dumps({"T": rows}).encode())


@fuzz_settings(200)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(st.floats(-5000, 5000), min_size=3, max_size=3))
def test_calibration_rigid_with_any_translation(q: list[float], t: list[float]) -> None:
    """Rigid transforms with translations up to 5000: metres accepted up to the rig's size, mm refused."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_quat(q).as_matrix(), t
    run("calibration", json.dumps({"T": T.tolist()}).encode())


def _write(tmp_path, text: str):
    path = tmp_path / "cal.json"
    path.write_text(text)
    return path


@pytest.mark.parametrize("loader", [load_transform, lambda p: perception_load_transform(p, "T_F_U")])
def test_regression_calibration_crashes(tmp_path, loader) -> None:
    """Bugs: deep nesting raised RecursionError, a 400-digit number OverflowError."""
    for text in ("[" * 100_000 + "]" * 100_000,
                 json.dumps({"T": [[10**400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})):
        with pytest.raises(ConfigError, match=r"cal\.json"):
            loader(_write(tmp_path, text))


@pytest.mark.parametrize("loader", [load_transform, lambda p: perception_load_transform(p, "T_F_U")])
def test_regression_calibration_in_millimetres_is_refused(tmp_path, loader) -> None:
    """Bug: a rigid T with its translation in mm (150 for 0.15 m) was taken as 150 m."""
    T = np.eye(4)
    T[:3, 3] = [0.0, 12.0, 150.0]
    with pytest.raises(ConfigError, match="millimetres"):
        loader(_write(tmp_path, json.dumps({"T": T.tolist()})))
    T[:3, 3] *= 1e-3
    np.testing.assert_allclose(loader(_write(tmp_path, json.dumps({"T": T.tolist()}))), T)
