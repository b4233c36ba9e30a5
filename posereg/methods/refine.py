"""ICP refinement that composes with any registration method (docs/DESIGN.md §4).

``Refined(method)`` runs the method (batched), then per instance (batched steps: methods/verify.py): its first
``candidates`` poses, near-duplicates (< 5°, < 5 % of the diameter) once, are all aligned point-to-plane and
ranked by the scene points' truncated mean distance to the model plus, with a :class:`View`, the silhouette
(off the mask) and free-space (in front of the observed depth) terms; the best ``keep`` are aligned on every
scene point, the mask pulling the silhouette back (depth and mask as L1 costs), and the best by the same
ranking is the pose (no view: Open3D ICP at half the distance), scored by its fitness. Why: the right pose is
often in an ICP basin of some hypothesis, not the first pick, so every hypothesis is aligned before any is
chosen. Measurements: docs/EXPERIMENTS.md, "Design notes moved from the code".
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.surface import SurfaceCache, SurfaceDistance, SurfaceParams, scene_cloud
from posereg.methods.base import KEEP, RegistrationMethod, RegistrationResult, View
from posereg.methods.icp import run_icp
from posereg.methods.verify import MaskPull, Silhouette, align_batch, distinct, surface_fitness

ICP_MODES = ("point", "plane")
COARSE_POINTS = 128  # scene points the coarse stage aligns (all starts together)
COARSE_SCALES = (2.0, 1.0)  # coarse stages' distances, × max_distance_mm
COARSE_ITERATIONS = 6  # point-to-plane steps per coarse stage (at most)
RANK_POINTS = 256  # scene points that rank the coarse poses (the picks' final ranking uses all of them)
FINE_SCALES = (1.0, 0.5)  # distances × max_distance_mm: the picks' batched ICP, then Open3D ICP of the best
FINE_ITERATIONS = 10  # point-to-plane steps of the picks (at most)
SILHOUETTE_SURFACE = SurfaceParams(n_samples=2000, voxel_rel=1.0 / 200.0)  # what is projected into the view
SILHOUETTE_RADIUS_PX = 5.0  # off the mask by this much or more: the full penalty
SILHOUETTE_WEIGHT = 4.0  # the silhouette term's weight against the truncated mean distance (÷ its cap)
L1_FLOOR = 2.0  # mm (px for the mask): residuals below it weigh as it in the picks' L1 alignment (1–3 tried)
FREE_SPACE_WEIGHT = (
    1.0  # the free-space term's weight (Silhouette.free_space; 1, 2, 4 tried, docs/EXPERIMENTS.md)
)
FREE_SPACE_INSET_PX = 3.0  # mask pixels this far inside its border only


class Refined(RegistrationMethod):
    """``method`` followed by verification + ICP; timings gain 'icp', matches are the inner method's."""

    def __init__(
        self,
        method: RegistrationMethod,
        mode: str = "point",
        max_distance_mm: float = 20.0,
        max_iterations: int = 30,
        surface: SurfaceParams = SurfaceParams(),
        candidates: int | None = None,
        keep: int | None = None,
    ):
        if mode not in ICP_MODES:
            raise ValueError(f"ICP mode must be one of {ICP_MODES}, got {mode!r}")
        candidates = method.default_candidates if candidates is None else candidates
        keep = KEEP if keep is None else keep
        if candidates < 1 or keep < 1:
            raise ValueError(f"candidates and keep must be at least 1, got {candidates}, {keep}")
        self.candidates = int(candidates)
        self.keep = int(keep)
        self.method = method
        self.mode = mode
        self.max_distance_mm = float(max_distance_mm)
        self.max_iterations = max_iterations
        self.surfaces = SurfaceCache(surface)  # every stage's correspondences and the ranking
        self.silhouette_surfaces = SurfaceCache(SILHOUETTE_SURFACE)  # samples with normals, projected
        self.name = f"{method.name}+icp" + ("-plane" if mode == "plane" else "")

    def refine(
        self,
        model: ObjectModel,
        target: np.ndarray,
        coarse: RegistrationResult,
        view: View | None = None,
    ) -> RegistrationResult:
        """Coarse alignment of the first ``candidates`` poses, then fine ICP from the best ``keep``."""
        t0 = time.perf_counter()
        scene, _ = scene_cloud(target)
        points = np.asarray(scene.points)  # (P, 3) distinct target points, camera frame, mm
        starts = coarse.transformation[None]  # (1, 4, 4)
        if coarse.candidates is not None and self.candidates > 1:
            starts = np.concatenate([starts, coarse.candidates[1 : self.candidates]])  # (H, 4, 4)
            starts = starts[distinct(starts, model.diameter)]  # near-duplicates align alike: once, the first
        d = self.max_distance_mm
        surface = self.surfaces.get(model)
        normals = np.asarray(surface.normals)  # (S, 3) unit normals of the dense samples
        near, fine = self.surfaces.grid(model, max(COARSE_SCALES) * d), self.surfaces.index(model)
        rng = np.random.default_rng(0)  # the subset depends on the cloud only
        perm = rng.permutation(len(points))
        sub = points[perm[:COARSE_POINTS]]  # (≤128, 3)
        coarse_mm = tuple(s * d for s in COARSE_SCALES)
        aligned = align_batch(near, normals, sub, starts, coarse_mm, COARSE_ITERATIONS)  # (H, 4, 4)
        sil = None if view is None else Silhouette(view, d, SILHOUETTE_RADIUS_PX)
        samples = self._silhouette_samples(model) if sil is not None else None
        cost = self._cost(fine, sil, samples)
        picks = [0]  # one start (RANSAC, FGR, ICP): nothing to rank
        if len(aligned) > 1:
            order = np.argsort(cost(points[perm[:RANK_POINTS]], aligned), kind="stable")  # ties: better start
            picks = [order[i] for i in distinct(aligned[order], model.diameter)][: self.keep]
        d_pick, d_final = (s * d for s in FINE_SCALES)
        pull, floor = None, None
        if sil is not None and samples is not None:  # the mask at the ranking cost's rate, both as L1 costs
            rate = SILHOUETTE_WEIGHT * (d / 2) / SILHOUETTE_RADIUS_PX  # mm of surface distance per px off
            pull, floor = MaskPull(sil, *samples, weight=rate), L1_FLOOR
        refined = align_batch(fine, normals, points, aligned[picks], (d_pick,), FINE_ITERATIONS, pull, floor)
        # ties keep the better-ranked pick
        T = refined[0] if len(refined) == 1 else refined[int(np.argmin(cost(points, refined)))]
        if pull is None:  # with the view, a depth-only polish would pull the pose off the mask again
            T, _ = run_icp(scene, surface, T, (d_final,), self.mode, self.max_iterations)
        fitness = float(surface_fitness(fine, points, T[None], d)[0][0])
        if fitness <= 0.0:  # no scene point near the model: a pose, but not one the data supports
            raise PoseregError(f"ICP found no correspondences within {d:.0f} mm of the refined pose")
        dt = time.perf_counter() - t0
        return RegistrationResult(
            R=T[:3, :3].copy(),
            t=T[:3, 3].copy(),
            score=fitness,
            matches=coarse.matches,
            match_points=coarse.match_points,
            fitness=fitness,
            timings={**coarse.timings, "icp": coarse.timings.get("icp", 0.0) + dt},
        )

    def _silhouette_samples(self, model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
        """The model's samples (S, 3) and unit normals (S, 3) that are projected into the view."""
        cloud = self.silhouette_surfaces.get(model)
        return np.asarray(cloud.points), np.asarray(cloud.normals)

    def _cost(
        self,
        fine: SurfaceDistance,
        sil: Silhouette | None,
        samples: tuple[np.ndarray, np.ndarray] | None,
    ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """What candidates are ranked by (lower is better): the scene points' mean distance to the surface
        truncated at max_distance_mm/2, over that cap, plus SILHOUETTE_WEIGHT × the silhouette excess and
        FREE_SPACE_WEIGHT × the free space of the model's ``samples`` (points, normals) when the view is
        known. The returned function maps scene points (P, 3) and poses (H, 4, 4) → (H,)."""
        tau = self.max_distance_mm / 2
        if sil is None or samples is None:
            return lambda pts, poses: surface_fitness(fine, pts, poses, tau)[1] / tau

        def cost(pts: np.ndarray, poses: np.ndarray) -> np.ndarray:
            trunc = surface_fitness(fine, pts, poses, tau)[1] / tau  # (H,) in [0, 1]
            cost = trunc + SILHOUETTE_WEIGHT * sil.excess(*samples, poses)
            if FREE_SPACE_WEIGHT:
                cost = cost + FREE_SPACE_WEIGHT * sil.free_space(*samples, poses, FREE_SPACE_INSET_PX)
            return cost

        return cost

    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        return self.refine(model, target, self.method.register(model, target, init, view), view)

    def register_batch(
        self,
        models: Sequence[ObjectModel],
        targets: Sequence[np.ndarray],
        inits: Sequence[np.ndarray | None] | None = None,
        views: Sequence[View | None] | None = None,
    ) -> list[RegistrationResult]:
        views = list(views) if views is not None else [None] * len(models)
        coarse = self.method.register_batch(models, targets, inits, views)
        return [self.refine(m, y, c, v) for m, y, c, v in zip(models, targets, coarse, views, strict=True)]
