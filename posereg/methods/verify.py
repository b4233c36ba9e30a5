"""Candidate verification against the model surface: many starting poses, one kept (methods/refine.py).

A learned method returns one pose per rotation hypothesis; the right one is often not its first pick but
lies within ICP's reach. Open3D ICP from each would rebuild a KD-tree of the model surface per call (costlier
than its iterations), so here all H starts are aligned together: one nearest-surface lookup of H·P points per
iteration and a batched point-to-plane Gauss-Newton step. The lookup is a voxel table built once per object
(:class:`~posereg.geometry.surface.SurfaceGrid`: fast, approximate) or the exact KD-tree index of the dense
surface, also built once. Measurements: docs/EXPERIMENTS.md, "Design notes moved from the code".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg.geometry.colour import chromaticity, log_luminance, pooled_correlation
from posereg.geometry.surface import SurfaceDistance, SurfaceGrid
from posereg.geometry.transforms import rotvec_to_matrix
from posereg.methods.base import View
from posereg.methods.config import VerifyConfig

DEFAULT = VerifyConfig()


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
    normals: np.ndarray,
    points: np.ndarray,
    starts: np.ndarray,
    distances_mm: tuple[float, ...],
    iterations: int,
    pull: MaskPull | None = None,
    l1_floor: float | None = None,
    config: VerifyConfig = DEFAULT,
    fixed_axes: np.ndarray | None = None,
) -> np.ndarray:
    """Point-to-plane ICP from every start at once; points (P, 3) camera frame, starts (H, 4, 4) → (H, 4, 4).

    ``normals`` (S, 3): unit normals of the surface's samples. One stage per distance (farther pairs dropped),
    ≤ ``iterations`` Gauss-Newton steps each (fewer once no pose moves by ``config.step_tol_*``): each scene
    point is pulled onto the tangent plane of its nearest sample, so a face slides along itself and a box or
    a can converges in a few steps where point-to-point creeps. A start with < ``config.min_pairs`` pairs in a
    stage keeps its pose; motions the pairs do not constrain (one planar face) are damped, not guessed.
    ``l1_floor`` (mm; px for the mask): a step weighs a pair 1 / max(|residual|, floor), IRLS for the sum of
    absolute distances (the ranking cost's shape), so a few far pairs no longer drag the pose. ``pull``
    (:class:`MaskPull`, needs the floor) also draws visible samples off the mask back on, weighed as ranked.
    ``fixed_axes`` (C, 3): unit model-frame axes no step turns about (a continuous symmetry: the pairs hardly
    constrain that turn, so each step would move it on noise; with colour the print places it instead).
    """
    if pull is not None and l1_floor is None:
        raise ValueError("the mask pull is weighed as an L1 cost: give l1_floor")
    poses = np.array(starts, np.float64)  # (H, 4, 4) model → camera
    points = np.asarray(points, np.float64)  # (P, 3) camera frame
    basis = np.eye(6)  # (6, F) the motions a step may make: all, or none about a fixed axis
    if fixed_axes is not None and len(fixed_axes):
        a = np.asarray(fixed_axes, np.float64).reshape(-1, 3)  # (C, 3)
        free = np.linalg.svd(a)[2][len(a) :].T if len(a) < 3 else np.zeros((3, 0))  # (3, 3 − C) ω ⟂ each
        basis = np.zeros((6, free.shape[1] + 3))
        basis[:3, : free.shape[1]], basis[3:, free.shape[1] :] = free, np.eye(3)
    eye = np.eye(basis.shape[1])
    for dist in distances_mm:
        for _ in range(iterations):
            q = to_model_frame(points, poses)  # (H, P, 3) model frame
            idx, d = surface.lookup(q)  # (H, P), (H, P)
            s, n = surface.samples[idx], normals[idx]  # (H, P, 3) nearest samples and their normals
            kept = d < dist  # (H, P)
            ok = kept.sum(1) >= config.min_pairs  # (H,)
            if not ok.any():
                break
            # q moved by a small rotation ω and translation v: residual (q − s)·n + ω·(q × n) + v·n
            A = np.concatenate([np.cross(q, n), n], axis=-1)  # (H, P, 6)
            b = np.einsum("hpk,hpk->hp", s - q, n)  # (H, P) signed distance to each tangent plane
            w = kept if l1_floor is None else kept / np.maximum(np.abs(b), l1_floor)  # (H, P)
            Aw = A * w[..., None]  # (H, P, 6), kept pairs only
            AtA = Aw.transpose(0, 2, 1) @ A  # (H, 6, 6)
            Atb = (Aw.transpose(0, 2, 1) @ b[..., None])[..., 0]  # (H, 6)
            if pull is not None and l1_floor is not None:
                JtJ, Jtr = pull.normal_equations(poses, kept.sum(1), l1_floor)  # (H, 6, 6), (H, 6)
                AtA, Atb = AtA + JtJ, Atb + Jtr
            if basis.shape[1] < 6:  # the step within the free motions: (H, F, F), (H, F)
                AtA, Atb = basis.T @ AtA @ basis, Atb @ basis
            damp = config.step_damping * np.trace(AtA, axis1=1, axis2=2) / len(eye) + 1e-12  # (H,)
            x = np.linalg.solve(AtA + damp[:, None, None] * eye, Atb[..., None])[..., 0]  # (H, F)
            x = x if basis.shape[1] == 6 else x @ basis.T  # (H, 6) [ω, v]
            x[~ok] = 0.0
            # q' = dR q + v with q = Rᵀ(p − t)  ⇒  R' = R dRᵀ, t' = t − R' v
            R = poses[:, :3, :3] @ rotvec_to_matrix(x[:, :3]).transpose(0, 2, 1)  # (H, 3, 3)
            poses[:, :3, 3] -= (R @ x[:, 3:, None])[..., 0]
            poses[:, :3, :3] = R
            if (np.linalg.norm(x[:, :3], axis=1) < config.step_tol_rad).all() and (
                np.linalg.norm(x[:, 3:], axis=1) < config.step_tol_mm
            ).all():
                break
    return poses


def distinct(
    poses: np.ndarray, diameter: float, deg: float = DEFAULT.duplicate_deg, rel: float = DEFAULT.duplicate_rel
) -> list[int]:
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
    (an occluder), should have been in the mask.
    """

    def __init__(self, view: View, tau_mm: float, radius_px: float):
        import cv2

        mask = np.asarray(view.mask, bool)  # (H, W)
        self.depth = np.asarray(view.depth_mm, np.float64)  # (H, W) mm
        self.K = np.asarray(view.K, np.float64)  # (3, 3)
        self.tau, self.radius = float(tau_mm), float(radius_px)
        self._nearest: np.ndarray | None = None  # (h', w', 2) nearest mask pixel of each crop pixel, lazily
        self._inset: np.ndarray | None = None  # (h', w') px from each mask pixel to the mask's border, lazily
        self._flat: tuple[np.ndarray, np.ndarray] | None = None  # the crop's depth and inset, flat, lazily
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
        _, seen, off, _ = self.project(samples, normals, poses)
        penalty = np.minimum(off / self.radius, 1.0)  # (H, S)
        n = seen.sum(1)  # (H,)
        return np.where(n > 0, (penalty * seen).sum(1) / np.maximum(n, 1), 1.0)

    def free_space(
        self, samples: np.ndarray, normals: np.ndarray, poses: np.ndarray, inset_px: float = 0.0
    ) -> np.ndarray:
        """Per pose (H, 4, 4): mean over the camera-facing samples (S, 3) with unit normals (S, 3) that land
        on the mask with a depth reading of how far they stand in front of it, min(max(d − z − τ, 0) / τ, 1),
        in [0, 1]. A surface in front of what the camera saw occupies space the camera saw through: a bowl
        placed upside down over the inside of an observed one, a box flipped so its far side bulges forward.
        Samples off the mask are the silhouette term's (:meth:`excess`); behind the depth, occluded. Only
        mask pixels at least ``inset_px`` inside its border count (depth and mask disagree at the edge)."""
        if self.empty:
            return np.zeros(len(poses))
        inset = self.inset()
        q, facing, u, v = self._pixels(samples, normals, poses)
        cu, cv = u - self.u0, v - self.v0
        ch, cw = self.off.shape
        inside = (cu >= 0) & (cu < cw) & (cv >= 0) & (cv < ch)
        cu, cv = np.clip(cu, 0, cw - 1), np.clip(cv, 0, ch - 1)
        h, w = self.depth.shape
        d = self.depth[np.clip(cv + self.v0, 0, h - 1), np.clip(cu + self.u0, 0, w - 1)]  # (H, S)
        on = facing & inside & (inset[cv, cu] > inset_px) & (d > 0) & (q[..., 2] > 0)  # (H, S)
        ahead = np.clip((d - q[..., 2] - self.tau) / self.tau, 0.0, 1.0)  # (H, S)
        n = on.sum(1)
        return np.where(n > 0, (ahead * on).sum(1) / np.maximum(n, 1), 0.0)

    def on_mask(
        self, samples: np.ndarray, normals: np.ndarray, poses: np.ndarray, inset_px: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The visible samples (S, 3) with unit normals (S, 3) of each pose (H, 4, 4) that land on the mask
        more than ``inset_px`` (≥ 0) inside its border, as (pose, sample, crop column, crop row) (Q,) each,
        poses ascending: what :meth:`project` marks seen there, gathered instead of masked (its (H, S)
        grid is mostly off the mask or facing away)."""
        R, t = poses[:, :3, :3], poses[:, :3, 3]  # (H, 3, 3), (H, 3)
        centre = -np.einsum("hji,hj->hi", R, t)  # (H, 3) the camera centre in the model frame
        facing = (normals * samples).sum(1)[None] < centre @ normals.T  # (H, S): n·(s − c) < 0
        pair = np.flatnonzero(facing)  # (P,) flat (pose, sample) indices, poses ascending
        q = (samples[None] @ R.transpose(0, 2, 1) + t[:, None]).reshape(-1, 3)[pair]  # (P, 3) camera frame
        z = np.maximum(q[:, 2], 1e-6)
        ch, cw = self.off.shape
        cu = np.rint(self.K[0, 0] * q[:, 0] / z + (self.K[0, 2] - self.u0)).astype(np.int64)  # (P,) crop px
        cv = np.rint(self.K[1, 1] * q[:, 1] / z + (self.K[1, 2] - self.v0)).astype(np.int64)
        keep = (q[:, 2] > 0) & (cu >= 0) & (cu < cw) & (cv >= 0) & (cv < ch)  # in the crop, so in the image
        pair, z, cu, cv = pair[keep], z[keep], cu[keep], cv[keep]
        depth, inset = self._crop_depth_inset()
        px = cv * cw + cu  # (P',) flat crop pixel
        d = depth[px]  # observed depth
        keep = ((d <= 0) | (z <= d + self.tau)) & (inset[px] > max(inset_px, 0.0))
        pair = pair[keep]
        return pair // len(samples), pair % len(samples), cu[keep], cv[keep]

    def _crop_depth_inset(self) -> tuple[np.ndarray, np.ndarray]:
        """The observed depth and :meth:`inset` over the crop, flat (h'·w',) each, once."""
        if self._flat is None:
            ch, cw = self.off.shape
            depth = self.depth[self.v0 : self.v0 + ch, self.u0 : self.u0 + cw]
            self._flat = (np.ascontiguousarray(depth).ravel(), self.inset().ravel())
        return self._flat

    def inset(self) -> np.ndarray:
        """(h', w') px from each crop pixel on the mask to the mask's border (0 off the mask), once."""
        if self._inset is None:
            import cv2

            self._inset = cv2.distanceTransform((self.off == 0).astype(np.uint8), cv2.DIST_L2, 3)
        return self._inset

    def nearest_mask_pixel(self, cu: np.ndarray, cv: np.ndarray) -> np.ndarray:
        """Crop pixels (...) → the image coordinates (..., 2) [u, v] of the mask pixel nearest each."""
        if self._nearest is None:
            import cv2

            crop = (self.off > 0).astype(np.uint8)  # 0 on the mask
            _, label = cv2.distanceTransformWithLabels(crop, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
            on = np.argwhere(crop == 0)  # (M, 2) [row, col], raster order = label order
            self._nearest = (on[label - 1][..., ::-1] + [self.u0, self.v0]).astype(np.float64)  # (h', w', 2)
        return self._nearest[cv, cu]

    def _pixels(
        self, samples: np.ndarray, normals: np.ndarray, poses: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The samples (S, 3) under each pose (H, 4, 4): camera-frame points (H, S, 3), facing the camera
        (H, S), and their pixels u, v (H, S) (rounded, unclipped)."""
        R, t = poses[:, :3, :3], poses[:, :3, 3]  # (H, 3, 3), (H, 3)
        q = samples[None] @ R.transpose(0, 2, 1) + t[:, None]  # (H, S, 3) camera frame
        facing = np.einsum("hsk,hsk->hs", normals[None] @ R.transpose(0, 2, 1), q) < 0  # (H, S)
        z = np.maximum(q[..., 2], 1e-6)  # (H, S)
        u = np.rint(self.K[0, 0] * q[..., 0] / z + self.K[0, 2]).astype(np.int64)  # (H, S) px
        v = np.rint(self.K[1, 1] * q[..., 1] / z + self.K[1, 2]).astype(np.int64)
        return q, facing, u, v

    def project(
        self, samples: np.ndarray, normals: np.ndarray, poses: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """The samples (S, 3) under each pose (H, 4, 4): camera-frame points (H, S, 3), visible (H, S), px
        off the mask (H, S) (∞ outside the crop) and their crop pixels (cu, cv) (H, S) each (clipped)."""
        q, facing, u, v = self._pixels(samples, normals, poses)
        h, w = self.depth.shape
        seen = facing & (q[..., 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # (H, S)
        d = self.depth[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]  # (H, S) observed depth
        seen &= (d <= 0) | (q[..., 2] <= d + self.tau)  # not behind an observed surface
        cu, cv = u - self.u0, v - self.v0  # (H, S) in the crop
        ch, cw = self.off.shape
        in_crop = (cu >= 0) & (cu < cw) & (cv >= 0) & (cv < ch)
        cu, cv = np.clip(cu, 0, cw - 1), np.clip(cv, 0, ch - 1)
        off = np.where(in_crop, self.off[cv, cu], np.inf)  # (H, S)
        return q, seen, off, (cu, cv)


@dataclass
class MaskPull:
    """Draws the visible model samples that land off the instance mask back onto it, in :func:`align_batch`.

    Why: depth alone lets a pose drift where depth and mask disagree by a few pixels (a face slides along
    itself, the sensor's edges pull), until a flipped pose ranks above the drifted right one. Each visible
    sample off the mask (by at most ``max_px``) adds a residual: the camera-frame x, y from its projection to
    the centre of the nearest mask pixel, at its depth, weighed as an L1 cost (IRLS, pixels below the floor
    count as the floor) at ``weight`` × (scene points kept) / (visible samples) mm per pixel, the ranking
    cost's own exchange rate, so the alignment lowers what the picks are then ranked by. Aiming at pixel
    centres draws the silhouette up to a pixel inside the mask's edge (~1 mm at 0.7 m). Measurements:
    docs/EXPERIMENTS.md, "Design notes moved from the code".
    """

    silhouette: Silhouette
    samples: np.ndarray  # (S, 3) model frame
    normals: np.ndarray  # (S, 3) unit
    weight: float = DEFAULT.pull_weight  # the ranking cost's exchange rate (VerifyConfig.pull_weight)
    max_px: float = DEFAULT.pull_max_px

    def normal_equations(
        self, poses: np.ndarray, kept: np.ndarray, floor_px: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """JᵀWJ (H, 6, 6) and JᵀWr (H, 6) of the off-mask residuals in align_batch's step x = [ω, v]
        (a scene point q in the model frame moves to dR q + v), with ``kept`` (H,) scene points per pose;
        each sample weighs 1 / max(its px off the mask, ``floor_px``) (one IRLS step of an L1 cost)."""
        H = len(poses)
        JtJ, Jtr = np.zeros((H, 6, 6)), np.zeros((H, 6))
        if self.silhouette.empty:
            return JtJ, Jtr
        sil = self.silhouette
        q, seen, off, (cu, cv) = sil.project(self.samples, self.normals, poses)  # (H, S, 3), (H, S) …
        h, s = np.nonzero(seen & (off > 0) & (off <= self.max_px))  # (Q,) (pose, sample) pairs off the mask
        if not len(h):
            return JtJ, Jtr
        z = q[h, s, 2]  # (Q,) mm
        f, c = sil.K[[0, 1], [0, 1]], sil.K[[0, 1], [2, 2]]  # (2,) focal lengths, principal point
        uv = f * q[h, s, :2] / z[:, None] + c  # (Q, 2) unrounded projections, px
        gap = sil.nearest_mask_pixel(cu[h, s], cv[h, s]) - uv  # (Q, 2) px to the nearest mask pixel's centre
        r = gap * z[:, None] / f  # (Q, 2) mm in the image plane at the sample's depth
        # the step moves the model point m by R([m]× ω − v) in the camera frame (first order)
        m, R = self.samples[s], poses[h, :3, :3]  # (Q, 3), (Q, 3, 3)
        m_x = np.zeros((len(m), 3, 3))  # [m]×
        m_x[:, 0, 1], m_x[:, 0, 2], m_x[:, 1, 2] = -m[:, 2], m[:, 1], -m[:, 0]
        m_x -= m_x.transpose(0, 2, 1)
        J = np.concatenate([R @ m_x, -R], axis=-1)[:, :2]  # (Q, 2, 6): image-plane rows only
        n_vis = np.maximum(seen.sum(1), 1)  # (H,)
        per_px = (self.weight * np.maximum(kept, 1) / n_vis)[h]  # (Q,) mm of surface distance per px
        # L1 in px of a residual in mm: Σ c·|gap| ≈ Σ c (f/z)² r² / |gap|
        px = np.maximum(np.linalg.norm(gap, axis=1), floor_px)  # (Q,) px off, floored
        wq = per_px[:, None] * (f / z[:, None]) ** 2 / px[:, None]  # (Q, 2) per image-plane row
        np.add.at(JtJ, h, np.einsum("qak,qal->qkl", J * wq[..., None], J))
        np.add.at(Jtr, h, np.einsum("qak,qa->qk", J * wq[..., None], r))
        return JtJ, Jtr


class ColourMatch:
    """How well a pose's visible model colours match the colour image inside the instance mask.

    Depth cannot tell a box from its 180° flip or a can from a turn about its axis; their prints can. Each
    of the model's ``samples`` (S, 3) with unit ``normals`` (S, 3) and ``colours`` (S, 3) in [0, 1] (model
    frame; denser than the silhouette's: a print is finer than an outline) that faces the camera, is
    visible and lands on the mask at least ``inset_px`` inside its border (colour and depth edges disagree
    by a pixel or two) is compared with the image, blurred by ``blur_px`` (a pose a few pixels off still
    matches its print), in :func:`~posereg.geometry.colour.chromaticity` (shading and exposure divide out)
    by :func:`~posereg.geometry.colour.pooled_correlation` (a gain and offset per channel, the white
    balance, cancel); a channel the model's visible part varies less in than ``std_floor`` weighs less;
    ``luminance``: log luminance instead (an achromatic print). EXPERIMENTS 18, 21, 22.

    ``ColourMatch(silhouette, rgb, points, normals, colours, 1.5, 1.0, 0.1).correlation(poses)`` → (H,) in
    [−1, 1], higher where the print lines up (Verified builds it once per instance and ranks with it).
    """

    def __init__(
        self,
        silhouette: Silhouette,
        rgb: np.ndarray,
        samples: np.ndarray,
        normals: np.ndarray,
        colours: np.ndarray,
        blur_px: float,
        inset_px: float,
        std_floor: float,
        luminance: bool = False,
    ):
        import cv2

        self.silhouette = silhouette
        self.samples, self.normals = samples, normals  # (S, 3), (S, 3) model frame
        self.inset_px = float(inset_px)
        self.std_floor = float(std_floor)
        features = log_luminance if luminance else chromaticity  # what image and model are compared in
        self.model = features(colours)  # (S, C) the samples' features
        if silhouette.empty:
            return
        g = int(np.ceil(4 * blur_px)) + 1  # the blur kernel's reach (OpenCV: 4σ): the crop grows by it
        h, w = np.shape(rgb)[:2]
        ch, cw = silhouette.off.shape
        v0, u0 = max(silhouette.v0 - g, 0), max(silhouette.u0 - g, 0)
        v1, u1 = min(silhouette.v0 + ch + g, h), min(silhouette.u0 + cw + g, w)
        img = np.asarray(rgb)[v0:v1, u0:u1, :3]  # only the mask's crop is ever compared
        img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
        img = cv2.GaussianBlur(img, (0, 0), blur_px) if blur_px > 0 else img
        dv, du = silhouette.v0 - v0, silhouette.u0 - u0
        self.image = features(img[dv : dv + ch, du : du + cw]).astype(np.float32)  # (h', w', C) the crop

    def correlation(self, poses: np.ndarray) -> np.ndarray:
        """Per pose (H, 4, 4): the colour correlation in [−1, 1] of the samples that land well inside the
        mask; 0 with too few."""
        sil = self.silhouette
        if sil.empty:
            return np.zeros(len(poses))
        h, s, cu, cv = sil.on_mask(self.samples, self.normals, poses, self.inset_px)  # (Q,) each
        image = self.image[cv, cu]  # (Q, C): on the mask, the crop pixel is exact
        return pooled_correlation(self.model[s], image, h, len(poses), None, self.std_floor)
