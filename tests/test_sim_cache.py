"""The phantom's disk cache: built once per key, read back equal, rebuilt on a new key or a bad file."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from spinemotion.mock_hw.phantom import cache
from spinemotion.mock_hw.phantom.fields import build_field, cached_field


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SPINEMOTION_CACHE", str(tmp_path))
    return tmp_path


def test_built_once_per_key_then_read_from_disk(cache_dir) -> None:
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(5.0)}

    first = cache.cached_arrays("t", {"k": 1}, build)
    second = cache.cached_arrays("t", {"k": 1}, build)
    assert len(calls) == 1 and np.array_equal(first["a"], second["a"])
    cache.cached_arrays("t", {"k": 2}, build)
    assert len(calls) == 2
    for path in (cache_dir / "t").glob("*.npz"):
        path.write_bytes(b"truncated")
    assert np.array_equal(cache.cached_arrays("t", {"k": 1}, build)["a"], np.arange(5.0)) and len(calls) == 3


def test_off_writes_nothing(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SPINEMOTION_CACHE", "off")
    assert cache.cache_dir() is None
    assert cache.cached_arrays("t", {"k": 1}, lambda: {"a": np.zeros(2)})["a"].shape == (2,)


def test_cached_field_equals_a_fresh_build(cache_dir) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    fresh = build_field(mesh, 1e-3)
    stored, again = cached_field(mesh, 1e-3), cached_field(mesh, 1e-3)
    assert len(list((cache_dir / "sdf").glob("*.npz"))) == 1
    for field in (stored, again):
        assert np.allclose(field.origin_m, fresh.origin_m) and field.spacing_m == fresh.spacing_m
        assert np.abs(field.sdf - fresh.sdf).max() < 1e-4  # surface sampling is random; the grid is not
    moved = mesh.copy()
    moved.apply_translation([1e-3, 0.0, 0.0])
    cached_field(moved, 1e-3)
    assert len(list((cache_dir / "sdf").glob("*.npz"))) == 2
