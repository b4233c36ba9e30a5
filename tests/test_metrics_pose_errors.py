"""Pose error functions: hand-computed values (identity, pure shifts, symmetric flips, known angles)."""

from __future__ import annotations

import numpy as np
import trimesh

from posereg.geometry.transforms import axis_angle, random_rotation
from posereg.metrics import pose_errors as E
from posereg.metrics.symmetry import symmetry_transforms

K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]])
T_CAM = np.array([10.0, -20.0, 700.0])


def _box() -> np.ndarray:
    """Vertices of an asymmetric-looking box 80 × 50 × 30 mm (as a vertex set it has 180° symmetries)."""
    return np.asarray(trimesh.creation.box(extents=(80, 50, 30)).vertices, np.float64)


def _diameter(pts):
    return float(np.linalg.norm(pts[:, None] - pts[None], axis=-1).max())


def test_identity_pose_has_zero_error():
    pts = _box()
    R = random_rotation(np.random.default_rng(0))
    syms = symmetry_transforms()
    assert E.mssd(R, T_CAM, R, T_CAM, pts, syms) == 0.0
    assert E.mspd(R, T_CAM, R, T_CAM, K, pts, syms) == 0.0
    assert E.add(R, T_CAM, R, T_CAM, pts) == 0.0
    assert E.adi(R, T_CAM, R, T_CAM, pts) == 0.0
    assert E.rotation_error(R, R) < 1e-5
    assert E.translation_error(T_CAM, T_CAM) == 0.0


def test_shift_by_tenth_of_diameter_along_x():
    pts = _box()
    d = _diameter(pts)
    R = axis_angle([0.3, 1.0, 0.2], 0.7)
    shift = np.array([0.1 * d, 0, 0])
    syms = symmetry_transforms()
    assert np.isclose(E.mssd(R, T_CAM + shift, R, T_CAM, pts, syms), 0.1 * d, rtol=1e-12)
    assert np.isclose(E.add(R, T_CAM + shift, R, T_CAM, pts), 0.1 * d, rtol=1e-12)
    assert np.isclose(E.translation_error(T_CAM + shift, T_CAM), 0.1 * d)
    # every projected point moves by fx · 0.1d / z along u, so the max is at the nearest vertex
    z = (pts @ R.T + T_CAM)[:, 2]
    assert np.isclose(
        E.mspd(R, T_CAM + shift, R, T_CAM, K, pts, syms), K[0, 0] * 0.1 * d / z.min(), rtol=1e-9
    )


def test_discrete_symmetry_makes_flipped_pose_score_zero():
    pts = _box()
    flip = np.eye(4)
    flip[:3, :3] = axis_angle([0, 0, 1], np.pi)  # the box maps onto itself under 180° about z
    R_g = axis_angle([1, 2, 3], 0.4)
    R_e = R_g @ flip[:3, :3]
    with_sym = symmetry_transforms([flip])
    without = symmetry_transforms()
    assert E.mssd(R_e, T_CAM, R_g, T_CAM, pts, with_sym) < 1e-9
    assert E.mspd(R_e, T_CAM, R_g, T_CAM, K, pts, with_sym) < 1e-6
    d = _diameter(pts)
    assert E.mssd(R_e, T_CAM, R_g, T_CAM, pts, without) > 0.5 * d  # a 180° flip moves the far corners most
    # ADD-S sees the same vertex set, ADD does not
    assert E.adi(R_e, T_CAM, R_g, T_CAM, pts) < 1e-6
    assert E.add(R_e, T_CAM, R_g, T_CAM, pts) > 0.3 * d


def test_continuous_symmetry_discretisation_is_within_one_percent():
    cyl = trimesh.creation.cylinder(radius=30, height=80, sections=64)
    pts = np.asarray(cyl.vertices)
    d = _diameter(pts)
    syms = symmetry_transforms(continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    R_g = axis_angle([1, 0.5, 0], 0.3)
    for angle in (0.004, 1.0, 2.5, np.pi):
        R_e = R_g @ axis_angle([0, 0, 1], angle)
        assert E.mssd(R_e, T_CAM, R_g, T_CAM, pts, syms) <= 0.01 * d
    # rotating about another axis is not a symmetry
    R_e = R_g @ axis_angle([1, 0, 0], 0.5)
    assert E.mssd(R_e, T_CAM, R_g, T_CAM, pts, syms) > 0.1 * d


def test_rotation_error_of_known_angle():
    R = random_rotation(np.random.default_rng(3))
    for deg in (1.0, 5.0, 45.0, 179.0):
        assert np.isclose(
            E.rotation_error(axis_angle([0.2, -1, 0.4], np.radians(deg)) @ R, R), deg, atol=1e-6
        )


def test_rotation_error_uses_the_inverse_for_non_orthonormal_gt():
    R_g = 1.002 * np.eye(3)  # real GT is scaled by up to 0.3 %
    assert E.rotation_error(R_g, R_g) < 1e-5


def test_adi_is_at_most_add():
    pts = _box()
    rng = np.random.default_rng(1)
    for _ in range(5):
        R_e, R_g = random_rotation(rng), random_rotation(rng)
        t_e = T_CAM + rng.normal(size=3) * 10
        assert E.adi(R_e, t_e, R_g, T_CAM, pts) <= E.add(R_e, t_e, R_g, T_CAM, pts) + 1e-9
