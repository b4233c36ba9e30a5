"""Candidate verification against the model surface: many starting poses, one kept (methods/refine.py).

A learned method returns one pose per rotation hypothesis; the right one is often not its first pick but
lies within ICP's reach. Running Open3D ICP from all of them is slow because every ``registration_icp``
call rebuilds a KD-tree of the model surface (≈ 3.5 ms for 13k points, more than an iteration costs).
Here all H starts are aligned together: one nearest-surface lookup of H·P points per iteration and a
batched Kabsch. The lookup is a voxel table built once per object (:class:`~posereg.methods.icp.SurfaceGrid`,
~0.4 ms per 3072 queries; an Open3D ``NearestNeighborSearch`` index takes ~1.7 ms, a ``RaycastingScene`` of
YCB-V's 15.7k-face meshes 12–17 ms), the ranking uses the exact index of the dense surface.

On the `prepare synth` test split (619 instances, the `cpu` DCP-MN, 24 hypotheses; docs/EXPERIMENTS.md)
ICP at 20 mm from the network's top 3 put 54 % under 10°; a coarse-to-fine schedule from all 24 starts
ranked by the fraction of scene points within 10 mm of the model, 76–77 %; ranked by their mean distance
truncated at 10 mm, 79 % (methods/refine.py).
"""

from __future__ import annotations

import numpy as np

from posereg.geometry.transforms import kabsch
from posereg.methods.icp import SurfaceDistance, SurfaceGrid


def to_model_frame(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Camera-frame points (P, 3) seen from model→camera poses (H, 4, 4) → (H, P, 3) model frame."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]  # (H, 3, 3), (H, 3)
    return (points[None] - t[:, None]) @ R  # (H, P, 3): (p − t) R = Rᵀ(p − t)


def surface_fitness(
    surface: SurfaceDistance, points: np.ndarray, poses: np.ndarray, tau_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: the fraction of points (P, 3) within tau of the surface (H,) and their mean distance
    truncated at tau (H,), what candidates are ranked by (lower is better)."""
    _, d = surface.closest(to_model_frame(points, poses))  # (H, P)
    return (d < tau_mm).mean(1), np.minimum(d, tau_mm).mean(1)


def align_batch(
    surface: SurfaceDistance | SurfaceGrid,
    points: np.ndarray,
    starts: np.ndarray,
    distances_mm: tuple[float, ...],
    iterations: int,
) -> np.ndarray:
    """Point-to-point ICP from every start at once; points (P, 3) camera frame, starts (H, 4, 4) → (H, 4, 4).

    One stage per distance (pairs farther than it are dropped), ``iterations`` nearest-neighbour + Kabsch
    steps each. A start with fewer than 3 pairs in a stage keeps its pose.
    """
    poses = np.array(starts, np.float64)  # (H, 4, 4)
    points = np.asarray(points, np.float64)  # (P, 3) camera frame
    y = np.broadcast_to(points, (len(poses), *points.shape))  # (H, P, 3)
    for dist in distances_mm:
        for _ in range(iterations):
            c, d = surface.closest(to_model_frame(points, poses))  # (H, P, 3) model frame, (H, P)
            w = (d < dist).astype(np.float64)  # (H, P)
            R, t = kabsch(c, y, w)  # camera ≈ R · model + t
            ok = w.sum(1) >= 3  # (H,)
            poses[ok, :3, :3] = R[ok]
            poses[ok, :3, 3] = t[ok]
    return poses


def distinct(poses: np.ndarray, diameter: float, deg: float = 5.0, rel: float = 0.05) -> list[int]:
    """Indices of poses (H, 4, 4), in order, dropping any within ``deg`` and rel·diameter of a kept one."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]  # (H, 3, 3), (H, 3)
    cos = (np.einsum("iab,jab->ij", R, R) - 1.0) / 2.0  # (H, H) cos of the angle between R_i and R_j
    near = (cos >= np.cos(np.radians(deg))) & (
        np.linalg.norm(t[:, None] - t[None], axis=-1) <= rel * diameter
    )  # (H, H)
    kept: list[int] = []
    for i in range(len(poses)):
        if not near[i, kept].any():
            kept.append(i)
    return kept
