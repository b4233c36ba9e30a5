"""Source and target clouds (posereg.geometry.clouds), docs/DESIGN.md §2."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from posereg._open3d import o3d
from posereg.errors import PoseregError
from posereg.geometry import clouds
from posereg.geometry.clouds import CloudParams
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import random_rotation, transform

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])  # LM camera


def _mesh() -> trimesh.Trimesh:
    """An asymmetric object: a box with an off-centre cylinder, in mm."""
    box = trimesh.creation.box((120.0, 80.0, 50.0))
    cyl = trimesh.creation.cylinder(radius=15.0, height=60.0)
    cyl.apply_translation([40.0, 20.0, 40.0])
    return trimesh.util.concatenate([box, cyl])


def _distance_to(mesh: trimesh.Trimesh, R, t, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (mm) from camera-frame points to the mesh posed at (R, t)."""
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(transform(mesh.vertices, R, t).astype(np.float32))
    m.triangle.indices = o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(m)
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def rendered():
    mesh = _mesh()
    R = random_rotation(np.random.default_rng(3))
    t = np.array([15.0, -25.0, 700.0])
    depth, label = DepthRenderer(K, 640, 480).render([(mesh.vertices, mesh.faces)], [(R, t)])
    return mesh, R, t, depth, label == 0


def test_defaults_are_the_official_codes():
    p = CloudParams()
    assert (p.n_source, p.n_target, p.n_surface_samples) == (1024, 768, 4096)
    assert p.voxel_mm == pytest.approx(1000 * 0.02 * np.sqrt(2) / 2) and round(p.voxel_mm, 3) == 14.142
    assert p.erode_mask is False


def test_backprojected_render_lies_on_the_posed_mesh(rendered):
    mesh, R, t, depth, mask = rendered
    pts = clouds.backproject(depth, mask, K)
    assert len(pts) == int(mask.sum()) > 3000
    d = _distance_to(mesh, R, t, pts)
    assert np.median(d) < 1.0  # the bound
    # The renderer and the back-projection share one pixel convention: a half-pixel mismatch would
    # put the median at ≈ 0.4 mm here.
    assert np.median(d) < 0.05 and np.percentile(d, 99) < 0.2


def test_backproject_formula():
    depth = np.zeros((4, 6), np.float32)
    depth[1, 4] = 800.0  # row v = 1, column u = 4
    mask = np.ones_like(depth, dtype=bool)
    Kp = np.array([[400.0, 0, 2.5], [0, 500.0, 1.5], [0, 0, 1]])
    (p,) = clouds.backproject(depth, mask, Kp)
    np.testing.assert_allclose(p, [(4 - 2.5) * 800 / 400, (1 - 1.5) * 800 / 500, 800])


def test_target_cloud_on_surface_fixed_count_deterministic(rendered):
    mesh, R, t, depth, mask = rendered
    size = float(np.abs(mesh.vertices).max())
    Y = clouds.target_cloud(depth, mask, K, size, np.random.default_rng(0))
    assert Y.shape == (768, 3) and Y.dtype == np.float32
    assert np.median(_distance_to(mesh, R, t, Y)) < 1.0  # voxel means of a surface stay near it
    # Under 768 voxels of 14.1 mm on this 120 mm object: the voxel is halved, then drawn with replacement.
    pts = clouds.backproject(depth, mask, K)
    pts = pts[np.abs(pts[:, 2] - np.median(pts[:, 2])) < size]
    assert len(clouds.voxel_downsample(pts, CloudParams().voxel_mm)) < 768
    half = clouds.voxel_downsample(pts, CloudParams().voxel_mm / 2)
    assert {tuple(p) for p in Y.tolist()} <= {tuple(p) for p in half.astype(np.float32).tolist()}
    np.testing.assert_array_equal(Y, clouds.target_cloud(depth, mask, K, size, np.random.default_rng(0)))
    assert not np.array_equal(Y, clouds.target_cloud(depth, mask, K, size, np.random.default_rng(1)))


def test_outlier_cut_removes_a_far_point():
    depth = np.zeros((60, 80), np.float32)
    depth[20:40, 30:50] = 700.0
    depth[25, 35] = 1400.0  # a background pixel inside the mask, 700 mm behind
    depth[26, 36] = 760.0  # within the object size: kept
    mask = depth > 0
    # 1 mm voxels keep every pixel (1.2 mm apart at 0.7 m); drawing all 399 survivors keeps each once.
    params = CloudParams(n_target=399, voxel_mm=1.0)
    Y = clouds.target_cloud(depth, mask, K, object_size=100.0, rng=np.random.default_rng(0), params=params)
    assert Y[:, 2].max() < 800 and np.isclose(Y[:, 2], 760.0).sum() == 1 and len(np.unique(Y, axis=0)) == 399
    # The cut is |z − median| < size: a point exactly at the size is dropped too.
    depth[26, 36] = 800.0
    Y = clouds.target_cloud(
        depth, depth > 0, K, object_size=100.0, rng=np.random.default_rng(0), params=params
    )
    assert Y[:, 2].max() == pytest.approx(700.0)


def test_short_clouds_are_drawn_with_replacement():
    depth = np.zeros((60, 80), np.float32)
    depth[30:34, 40:45] = 650.0  # 20 pixels, all in one 14 mm voxel (and 2 at half voxel)
    Y = clouds.target_cloud(depth, depth > 0, K, 50.0, np.random.default_rng(0))
    assert Y.shape == (768, 3)
    assert len(np.unique(Y, axis=0)) <= 20
    pts = np.random.default_rng(0).random((5, 3))
    drawn = clouds.draw(pts, 12, np.random.default_rng(0))
    assert drawn.shape == (12, 3) and {tuple(p) for p in drawn} <= {tuple(p) for p in pts}
    assert len(np.unique(clouds.draw(pts, 5, np.random.default_rng(0)), axis=0)) == 5  # no replacement


def test_too_few_points_raise_naming_the_instance():
    depth = np.zeros((60, 80), np.float32)
    depth[10, 10:13] = 700.0
    with pytest.raises(PoseregError, match=r"^scene 2 im 3: only 3 valid depth pixels"):
        clouds.target_cloud(depth, depth > 0, K, 50.0, np.random.default_rng(0), where="scene 2 im 3")
    mask = np.zeros_like(depth, dtype=bool)
    mask[30:40, 30:40] = True  # mask over missing depth
    with pytest.raises(PoseregError, match="only 0 valid depth pixels"):
        clouds.target_cloud(depth, mask, K, 50.0, np.random.default_rng(0))


def test_erosion_shrinks_the_mask():
    mask = np.zeros((30, 30), bool)
    mask[10:20, 10:20] = True
    er = clouds.erode(mask)
    assert er.sum() == 64 and np.all(mask[er])  # 2×2 kernel, 2 iterations: 10×10 → 8×8, inside
    thin = np.zeros((30, 30), bool)
    thin[5:25, 14:16] = True  # a 2-px-wide sliver vanishes
    assert not clouds.erode(thin).any()
    depth = np.where(thin, 700.0, 0.0).astype(np.float32)
    clouds.target_cloud(depth, thin, K, 50.0, np.random.default_rng(0))  # fine without erosion
    with pytest.raises(PoseregError, match="only 0 valid depth pixels"):
        clouds.target_cloud(depth, thin, K, 50.0, np.random.default_rng(0), CloudParams(erode_mask=True))


def test_surface_samples_are_area_weighted():
    box = trimesh.creation.box((200.0, 100.0, 10.0))  # the two ±z faces hold 40000/46000 of the area
    pts = clouds.surface_samples(box.vertices, box.faces, 4096, np.random.default_rng(0))
    assert pts.shape == (4096, 3)
    on_big = np.isclose(np.abs(pts[:, 2]), 5.0)
    assert on_big.mean() == pytest.approx(40000 / 46000, abs=0.03)
    assert np.all(np.abs(pts) <= [100 + 1e-6, 50 + 1e-6, 5 + 1e-6])


def test_source_cloud_fixed_count_near_surface_deterministic():
    mesh = _mesh()
    X = clouds.source_cloud(mesh.vertices, mesh.faces, np.random.default_rng(0))
    assert X.shape == (1024, 3) and X.dtype == np.float32
    d = _distance_to(mesh, np.eye(3), np.zeros(3), X)
    assert np.median(d) < 1.0
    X2 = clouds.source_cloud(mesh.vertices, mesh.faces, np.random.default_rng(0))
    np.testing.assert_array_equal(X, X2)
    big = mesh.copy().apply_scale(2.0)  # 240 mm: 1024 voxels survive (at the halved voxel)
    pool = clouds.source_pool(big.vertices, big.faces, np.random.default_rng(0))
    assert len(pool) >= 1024
    assert len(np.unique(clouds.draw(pool, 1024, np.random.default_rng(0)), axis=0)) == 1024


def test_small_models_halve_the_voxel():
    box = trimesh.creation.box((40.0, 30.0, 20.0))  # too small for 1024 voxels of 14 mm, even at 7 mm
    rng = np.random.default_rng(0)
    pts = clouds.surface_samples(box.vertices, box.faces, 4096, np.random.default_rng(0))
    full = len(clouds.voxel_downsample(pts, CloudParams().voxel_mm))
    pool = clouds.source_pool(box.vertices, box.faces, rng)
    assert full < len(pool) < 1024  # the halved voxel was used
    X = clouds.source_cloud(box.vertices, box.faces, np.random.default_rng(0))
    assert X.shape == (1024, 3)  # with replacement
