"""Procedural objects: watertight, sized and centred as asked, deterministic, and without symmetries."""

import numpy as np
import pytest
import trimesh

from posereg._open3d import o3d
from posereg.geometry.transforms import axis_angle, diameter_of
from posereg.synth.objects import OBJECT_KINDS, make_object, object_diameters, procedural_objects


def _symmetry_deviations(mesh: trimesh.Trimesh) -> dict[str, float]:
    """Max distance (/diameter) of the surface, mapped by each candidate symmetry, to the surface itself.

    Candidates: rotations by 2π/k (k = 2..6) about each principal axis of the surface samples and
    the mirrors across each principal plane (any symmetry axis or mirror plane is principal).
    A symmetry gives ≈ 0 (sampling only); BOP-style symmetry annotation uses a few % of the diameter.
    """
    pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    c = pts.mean(0)
    X = pts - c  # (P, 3)
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    d = diameter_of(mesh.vertices)
    out = {}

    def dev(M):
        Y = (X @ M.T + c).astype(np.float32)
        return float(scene.compute_distance(o3d.core.Tensor(Y)).numpy().max() / d)

    for i, a in enumerate(Vt):
        for k in range(2, 7):
            out[f"rot axis {i} by 360/{k}"] = dev(axis_angle(a, 2 * np.pi / k))
        out[f"mirror {i}"] = dev(np.eye(3) - 2 * np.outer(a, a))
    return out


def test_symmetry_check_detects_a_symmetric_shape():
    box = trimesh.creation.box(extents=(100, 60, 30))
    dev = _symmetry_deviations(box)
    assert min(dev.values()) < 0.015  # a box is 2-fold symmetric and mirror symmetric
    assert dev["rot axis 0 by 360/3"] > 0.04


@pytest.mark.parametrize("kind", OBJECT_KINDS)
def test_every_kind_is_asymmetric_watertight_sized_and_centred(kind):
    mesh = make_object(kind, 180.0, np.random.default_rng(3))
    assert mesh.is_watertight
    assert len(mesh.faces) < 5000
    assert diameter_of(mesh.vertices) == pytest.approx(180.0, rel=1e-6)
    lo, hi = mesh.bounds
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-6)  # bbox-centred like BOP models
    dev = _symmetry_deviations(mesh)
    worst = min(dev, key=dev.get)
    assert dev[worst] > 0.05, f"{kind} is nearly symmetric under {worst} ({dev[worst]:.3f} of the diameter)"


def test_procedural_set_is_diverse_and_deterministic():
    a = procedural_objects(5, np.random.default_rng(0))
    b = procedural_objects(5, np.random.default_rng(0))
    c = procedural_objects(5, np.random.default_rng(1))
    assert len({k for k, _ in a}) == 5  # distinct kinds
    diam = np.array([diameter_of(m.vertices) for _, m in a])
    assert diam.min() >= 100 - 1e-6 and diam.max() <= 300 + 1e-6  # LINEMOD's range
    # small and large objects, as real datasets: one in the lowest fifth of log[100, 300], one in the highest
    assert diam.max() / diam.min() > 3.0**0.6 - 1e-9
    for (ka, ma), (kb, mb) in zip(a, b, strict=True):
        assert ka == kb
        np.testing.assert_array_equal(ma.vertices, mb.vertices)
    assert any(
        ka != kc or ma.vertices.shape != mc.vertices.shape or not np.allclose(ma.vertices, mc.vertices)
        for (ka, ma), (kc, mc) in zip(a, c, strict=True)
    )


def test_diameters_cover_the_range_in_strata():
    d = np.sort(object_diameters(6, np.random.default_rng(0), 50.0, 400.0))
    edges = np.geomspace(50.0, 400.0, 7)
    assert np.all((d >= edges[:-1]) & (d <= edges[1:]))  # one per log-stratum


def test_more_objects_than_kinds_and_bad_kind():
    objs = procedural_objects(len(OBJECT_KINDS) + 2, np.random.default_rng(0))
    assert len(objs) == len(OBJECT_KINDS) + 2
    with pytest.raises(ValueError, match="unknown object kind"):
        make_object("teapot", 100.0, np.random.default_rng(0))
