"""The per-model disk cache: a second process-like cache loads what the first built, identically."""

from __future__ import annotations

import numpy as np
import pytest

from posereg import diskcache
from posereg.bop.types import ObjectModel
from posereg.geometry import surface
from posereg.synth.objects import make_object


@pytest.fixture
def model() -> ObjectModel:
    mesh = make_object("jug", 150.0, np.random.default_rng(4))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return ObjectModel(obj_id=0, vertices=V, faces=F, diameter=150.0)


def _fail(*a, **k):
    raise AssertionError("rebuilt although cached")


def test_second_cache_loads_the_first_ones_surface_and_grid(model, tmp_path, monkeypatch):
    monkeypatch.setenv(diskcache.ENV, str(tmp_path))
    first = surface.SurfaceCache()
    pts, grid = np.asarray(first.get(model).points), first.grid(model, 30.0)
    assert len(list(tmp_path.glob("surface-*.npz"))) == 1 and len(list(tmp_path.glob("grid-*.npz"))) == 1

    monkeypatch.setattr(surface, "surface_cloud", _fail)
    monkeypatch.setattr(surface.SurfaceDistance, "nearest", _fail)
    second = surface.SurfaceCache()
    np.testing.assert_array_equal(np.asarray(second.get(model).points), pts)
    np.testing.assert_array_equal(second.grid(model, 30.0).table, grid.table)


def test_the_key_is_the_mesh_content_and_bad_entries_are_rebuilt(model, tmp_path, monkeypatch):
    monkeypatch.setenv(diskcache.ENV, str(tmp_path))
    built = np.asarray(surface.SurfaceCache().get(model).points)
    moved = ObjectModel(obj_id=0, vertices=model.vertices + 1.0, faces=model.faces, diameter=150.0)
    surface.SurfaceCache().get(moved)  # same obj_id, other mesh: its own entry
    entries = sorted(tmp_path.glob("surface-*.npz"))
    assert len(entries) == 2
    for e in entries:
        e.write_bytes(b"not an npz")
    again = np.asarray(surface.SurfaceCache().get(model).points)  # rebuilt from the mesh, not read
    np.testing.assert_array_equal(again, built)
    monkeypatch.setattr(surface, "surface_cloud", _fail)  # the bad entry was written over with a good one
    np.testing.assert_array_equal(np.asarray(surface.SurfaceCache().get(model).points), built)
    monkeypatch.setenv(diskcache.ENV, "off")
    assert (
        diskcache.cache_folder() is None
        and diskcache.load("surface", "x", (), surface.SURFACE_ARRAYS) is None
    )
