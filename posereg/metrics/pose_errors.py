"""Pose error functions of the BOP toolkit (pose_error.py), vectorised over symmetries. Lengths in mm.

Every function compares one estimate (R_e, t_e) with one GT pose (R_g, t_g). The symmetry-aware errors take
the (S, 4, 4) transformations of :func:`posereg.metrics.symmetry.symmetry_transforms` and return the
minimum over them, so a pose that differs from the GT by a declared symmetry scores 0.
VSD lives in :mod:`posereg.metrics.vsd` because it needs rendered depth.
"""

from __future__ import annotations

import math

import numpy as np

from posereg._open3d import o3d

_CHUNK = 2_000_000  # max S·V·3 floats held at once


def _sym_offsets(R_e, t_e, R_g, t_g, syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per symmetry S: R_e x + t_e − (R_g (S_R x + S_t) + t_g) = A x + b. Returns A (S,3,3), b (S,3)."""
    R_e, R_g = np.asarray(R_e, np.float64), np.asarray(R_g, np.float64)
    t_e, t_g = np.asarray(t_e, np.float64).reshape(3), np.asarray(t_g, np.float64).reshape(3)
    R_gs = R_g[None] @ syms[:, :3, :3]  # (S, 3, 3)
    t_gs = syms[:, :3, 3] @ R_g.T + t_g  # (S, 3)
    return R_e[None] - R_gs, t_e[None] - t_gs


def mssd(R_e, t_e, R_g, t_g, pts: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Surface Distance: min_S max_x ‖R_e x + t_e − (R_g S x + t_g)‖ (mm).

    pts: (V, 3) model vertices (models_eval), syms: (S, 4, 4).
    """
    pts = np.asarray(pts, np.float64)
    A, b = _sym_offsets(R_e, t_e, R_g, t_g, syms)
    best = math.inf
    step = max(1, _CHUNK // (3 * len(pts)))
    for i in range(0, len(syms), step):
        d = np.einsum("sij,vj->svi", A[i : i + step], pts) + b[i : i + step, None, :]  # (s, V, 3)
        best = min(best, float(np.sqrt((d * d).sum(-1)).max(axis=1).min()))
    return best


def project(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pinhole projection of (..., V, 3) model points posed by R (..., 3, 3), t (..., 3): (..., V, 2) px."""
    X = pts @ np.swapaxes(R, -1, -2) + t[..., None, :]  # (..., V, 3) camera frame
    x = X @ np.asarray(K, np.float64).T  # (..., V, 3)
    return x[..., :2] / x[..., 2:3]


def mspd(R_e, t_e, R_g, t_g, K: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Projection Distance: min_S max_x ‖π(R_e x + t_e) − π(R_g S x + t_g)‖ (px)."""
    pts = np.asarray(pts, np.float64)
    R_e, R_g = np.asarray(R_e, np.float64), np.asarray(R_g, np.float64)
    t_e, t_g = np.asarray(t_e, np.float64).reshape(3), np.asarray(t_g, np.float64).reshape(3)
    p_e = project(pts, K, R_e, t_e)  # (V, 2)
    R_gs = R_g[None] @ syms[:, :3, :3]  # (S, 3, 3)
    t_gs = syms[:, :3, 3] @ R_g.T + t_g  # (S, 3)
    best = math.inf
    step = max(1, _CHUNK // (3 * len(pts)))
    for i in range(0, len(syms), step):
        p_g = project(pts[None], K, R_gs[i : i + step], t_gs[i : i + step])  # (s, V, 2)
        d = p_e[None] - p_g
        best = min(best, float(np.sqrt((d * d).sum(-1)).max(axis=1).min()))
    return best


def add(R_e, t_e, R_g, t_g, pts: np.ndarray) -> float:
    """ADD: mean distance between corresponding model points under the two poses (mm)."""
    A, b = _sym_offsets(R_e, t_e, R_g, t_g, np.eye(4)[None])
    d = np.asarray(pts, np.float64) @ A[0].T + b[0]  # (V, 3)
    return float(np.sqrt((d * d).sum(-1)).mean())


def adi(R_e, t_e, R_g, t_g, pts: np.ndarray) -> float:
    """ADD-S (ADI): mean distance from each GT-posed point to the closest estimate-posed point (mm)."""
    pts = np.asarray(pts, np.float64)
    p_e = pts @ np.asarray(R_e, np.float64).T + np.asarray(t_e, np.float64).reshape(1, 3)
    p_g = pts @ np.asarray(R_g, np.float64).T + np.asarray(t_g, np.float64).reshape(1, 3)
    cloud_e = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_e))
    cloud_g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_g))
    return float(np.asarray(cloud_g.compute_point_cloud_distance(cloud_e)).mean())


def rotation_error(R_e, R_g) -> float:
    """Geodesic angle arccos((tr(R_e R_g⁻¹) − 1) / 2), degrees (BOP ``re``; real GT R is not orthonormal)."""
    c = 0.5 * (np.trace(np.asarray(R_e, np.float64) @ np.linalg.inv(np.asarray(R_g, np.float64))) - 1.0)
    return math.degrees(math.acos(min(1.0, max(-1.0, float(c)))))


def translation_error(t_e, t_g) -> float:
    """‖t_e − t_g‖ in mm (BOP ``te``)."""
    return float(np.linalg.norm(np.asarray(t_e, np.float64).ravel() - np.asarray(t_g, np.float64).ravel()))
