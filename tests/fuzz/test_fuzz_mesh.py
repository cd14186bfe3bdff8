"""Fuzzed vertebra meshes (PLY, STL, OBJ in mm) through the phantom's and the fusion model's readers,
and fuzzed spine model folders: ConfigError naming the file, or a finite triangle mesh of vertebra size
in metres."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from fuzzhelp import CASES, fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.errors import ConfigError
from spinemotion.fusion.spine_model import load_model, read_mesh_mm
from spinemotion.mock_hw.phantom.anatomy import load_anatomy

SEEDS = fuzzing.seeds("mesh")


def _ascii_ply(vertices: list[list[float]], faces: list[list[int]]) -> bytes:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x",
             "property float y", "property float z", f"element face {len(faces)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(repr(float(v)) for v in vertex) for vertex in vertices]
    lines += [" ".join(str(i) for i in [len(face), *face]) for face in faces]
    return ("\n".join(lines) + "\n").encode()


@fuzz_settings(150)
@given(st.integers(0, 2), st.binary(max_size=300))
def test_mesh_random_bytes(kind: int, data: bytes) -> None:
    run("mesh", bytes([kind]) + data)


@fuzz_settings(250)
@given(mutated(SEEDS, keep_prefix=1))
def test_mesh_mutated_files(data: bytes) -> None:
    run("mesh", data)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")  # trimesh's float32 cast
@fuzz_settings(150)
@given(st.lists(st.lists(nasty_floats(), min_size=3, max_size=3), min_size=0, max_size=6),
       st.lists(st.lists(st.integers(-2, 8), min_size=3, max_size=3), min_size=0, max_size=6))
def test_mesh_any_vertices_and_faces(vertices: list[list[float]], faces: list[list[int]]) -> None:
    run("mesh", b"\0" + _ascii_ply(vertices, faces))


@fuzz_settings(60)
@given(st.sampled_from([1e-3, 1.0, 25.4, 1e3]), st.floats(-1e4, 1e4))
def test_mesh_in_any_unit(scale: float, offset: float) -> None:
    """A 40 mm vertebra-like sphere written in metres, mm, inches or micrometres, anywhere."""
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=20.0 * scale / 1.0)
    sphere.apply_translation([offset, 0.0, 0.0])
    run("mesh", b"\0" + sphere.export(file_type="ply"))


def test_regression_two_dimensional_obj_vertices(tmp_path) -> None:
    """Bug: an OBJ whose vertex lines have two coordinates loaded as a mesh with (n, 2) vertices, and
    read_mesh_mm's scaling raised a numpy broadcasting ValueError."""
    path = tmp_path / "L1.obj"
    path.write_text("v 0 0\nv 30 0\nv 0 30\nv 30 30\nf 1 2 3\nf 2 3 4\nf 1 3 4\nf 1 2 4\n")
    with pytest.raises(ConfigError, match=r"L1\.obj"):
        read_mesh_mm(path)


def _model_folder(tmp_path, frames: object) -> None:
    for i, level in enumerate(("L1", "L2", "L3")):
        sphere = trimesh.creation.icosphere(subdivisions=1, radius=15.0)
        sphere.apply_translation([0.0, 0.0, 100.0 - 40.0 * i])
        sphere.export(tmp_path / f"{level}.ply")
    (tmp_path / "frames.json").write_text(json.dumps(frames))


@fuzz_settings(40)
@given(st.lists(st.lists(st.one_of(nasty_floats(), st.integers(-10**400, 10**400)), min_size=4, max_size=4),
                min_size=3, max_size=5))
def test_model_frames_of_any_matrix(tmp_path_factory, rows: list[list[object]]) -> None:
    """frames.json beside the meshes: any T_C_L either loads as a rigid transform in metres or raises."""
    CASES["mesh"] += 1
    folder = tmp_path_factory.mktemp("model")
    axes = {"superior": [0.0, 0.0, 1.0], "anterior": [1.0, 0.0, 0.0]}
    _model_folder(folder, {"axes": axes, "vertebrae": {lv: {"T_C_L": rows} for lv in ("L1", "L2", "L3")}})
    try:
        model = load_model(folder)
    except ConfigError as err:
        assert "frames.json" in str(err)
        return
    for T in model.T_C_L0.values():
        fuzzing.rigid_in_metres(T, "model T_C_L")


def test_regression_model_frames_not_rigid(tmp_path) -> None:
    """Bug: frames.json's T_C_L was used without a check: a NaN, a non-rigid or a 3x3 matrix made
    silently wrong vertebra frames (or a numpy error later)."""
    axes = {"superior": [0.0, 0.0, 1.0], "anterior": [1.0, 0.0, 0.0]}
    bad = np.eye(4)
    bad[0, 0] = 2.0
    for T in (bad.tolist(), np.eye(3).tolist(), [[float("nan")] * 4] * 4):
        _model_folder(tmp_path, {"axes": axes, "vertebrae": {lv: {"T_C_L": T} for lv in ("L1", "L2", "L3")}})
        with pytest.raises(ConfigError, match=r"frames\.json"):
            load_model(tmp_path)


def test_anatomy_folder_with_one_bad_mesh(tmp_path) -> None:
    """A folder of good meshes and one corrupt file: the error names the corrupt file."""
    for i, level in enumerate(("L1", "L2", "L3")):
        sphere = trimesh.creation.icosphere(subdivisions=1, radius=15.0)
        sphere.apply_translation([0.0, 0.0, 100.0 - 40.0 * i])
        sphere.export(tmp_path / f"{level}.ply")
    (tmp_path / "L4.stl").write_bytes(b"solid x\nfacet normal 0 0 1\nouter loop\nvertex nan 0 0\n")
    with pytest.raises(ConfigError, match=r"L4\.stl"):
        load_anatomy(tmp_path)
