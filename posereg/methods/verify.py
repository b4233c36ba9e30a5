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
from posereg.methods.base import View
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


class Silhouette:
    """How far a pose's model sticks out of the instance mask, where the camera would have seen it.

    Scene-to-model distances cannot reject a pose that explains every target point but puts the rest of
    the object where the camera saw something else (a bottle lying the wrong way along its axis, a box
    rotated so that a side face would show). Projecting the model's camera-facing samples into the view
    can: a sample that lands off the mask, with no observed surface more than ``tau_mm`` in front of it
    (an occluder), should have been in the mask. On the 260 real YCB-V instances with the `cpu` DCP-MN's
    24 refined candidates, adding this term to the ranking raised the picks within MSSD < 0.1·diameter from
    32 to 50 % (docs/EXPERIMENTS.md).
    """

    def __init__(self, view: View, tau_mm: float, radius_px: float):
        import cv2

        mask = np.asarray(view.mask, bool)  # (H, W)
        self.depth = np.asarray(view.depth_mm, np.float64)  # (H, W) mm
        self.K = np.asarray(view.K, np.float64)  # (3, 3)
        self.tau, self.radius = float(tau_mm), float(radius_px)
        vs, us = np.nonzero(mask)
        self.empty = len(us) == 0
        if self.empty:
            return
        g = int(np.ceil(radius_px)) + 1  # the distance matters out to radius_px only: crop there
        h, w = mask.shape
        self.u0, self.v0 = max(int(us.min()) - g, 0), max(int(vs.min()) - g, 0)
        u1, v1 = min(int(us.max()) + g + 1, w), min(int(vs.max()) + g + 1, h)
        crop = (~mask[self.v0 : v1, self.u0 : u1]).astype(np.uint8)  # (h', w') 1 off the mask
        self.off = cv2.distanceTransform(crop, cv2.DIST_L2, 3)  # (h', w') px to the nearest mask pixel

    def excess(self, samples: np.ndarray, normals: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Per pose (H, 4, 4): mean over the visible camera-facing samples (S, 3) with unit normals (S, 3)
        (model frame) of min(distance off the mask / radius_px, 1), in [0, 1]; 1 if none is visible."""
        if self.empty:
            return np.zeros(len(poses))
        R, t = poses[:, :3, :3], poses[:, :3, 3]  # (H, 3, 3), (H, 3)
        q = samples[None] @ R.transpose(0, 2, 1) + t[:, None]  # (H, S, 3) camera frame
        facing = np.einsum("hsk,hsk->hs", normals[None] @ R.transpose(0, 2, 1), q) < 0  # (H, S)
        z = np.maximum(q[..., 2], 1e-6)  # (H, S)
        u = np.rint(self.K[0, 0] * q[..., 0] / z + self.K[0, 2]).astype(np.int64)  # (H, S) px
        v = np.rint(self.K[1, 1] * q[..., 1] / z + self.K[1, 2]).astype(np.int64)
        h, w = self.depth.shape
        seen = facing & (q[..., 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # (H, S)
        d = self.depth[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]  # (H, S) observed depth
        seen &= (d <= 0) | (q[..., 2] <= d + self.tau)  # not behind an observed surface
        cu, cv = u - self.u0, v - self.v0  # (H, S) in the crop
        ch, cw = self.off.shape
        in_crop = (cu >= 0) & (cu < cw) & (cv >= 0) & (cv < ch)
        off = np.where(in_crop, self.off[np.clip(cv, 0, ch - 1), np.clip(cu, 0, cw - 1)], np.inf)  # (H, S)
        penalty = np.minimum(off / self.radius, 1.0)  # (H, S)
        n = seen.sum(1)  # (H,)
        return np.where(n > 0, (penalty * seen).sum(1) / np.maximum(n, 1), 1.0)
