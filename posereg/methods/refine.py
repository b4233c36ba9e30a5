"""ICP refinement that composes with any registration method (DESIGN.md §4).

``Refined(method)`` runs the method, then verifies and refines its poses against the model:

1. **Coarse**, every start at once (``methods/verify.py``): the method's first ``candidates`` ranked poses
   (the learned methods return one per rotation hypothesis, PPF its pose clusters; others one pose) get
   point-to-point ICP of 128 scene points to a coarse surface sample (looked up in a voxel grid,
   :class:`~posereg.methods.icp.SurfaceGrid`) at 4×, 2× and 1× ``max_distance_mm`` (8 steps each).
2. **Rank**: by the mean distance of 256 scene points to the model surface, each truncated at
   ``max_distance_mm``/2, over that cap; when the :class:`~posereg.methods.base.View` is known, plus
   ``SILHOUETTE_WEIGHT`` × how far the model's visible samples fall off the instance mask
   (:class:`~posereg.methods.verify.Silhouette`). Lower is better; near-duplicate poses (< 5°, < 5 % of
   the diameter) count once.
3. **Fine**: Open3D ICP (point-to-point as the official code, or point-to-plane on the mesh normals) on all
   scene points from the best ``keep`` at ``max_distance_mm``; the best of them by the same ranking gets a
   last ICP at half that distance and is the pose.

Batched methods stay batched: the inner :meth:`register_batch` runs first, refinement per instance after.
The score becomes the fitness (inlier fraction of the target within ``max_distance_mm``), comparable across
methods. Why this design: on a `prepare synth` test split (619 instances, the `cpu` DCP-MN, 24 hypotheses)
one Open3D ICP at 20 mm from the network's pick put 46 % under 10°, the same from its top 3 54 %, and the
scheme above 79 % at ≈ 52 ms per instance (docs/EXPERIMENTS.md); the right pose is often not the
network's first pick but is within a wider ICP basin of one of its hypotheses. The truncated mean
distance ranks better than the fraction of points within the threshold, which saturates: on YCB-V boxes and
cans a flipped pose explains every visible point within 10 mm, only less closely (78.8 vs 76.1 % on the
synthetic split, best 3 refined). Scene-to-model distances cannot see a pose that fits the visible points
but puts the rest of the object where the camera saw something else; the silhouette term does: on the 260
real YCB-V instances it took the `cpu` DCP-MN + ICP from AR 0.501 to 0.555 (docs/EXPERIMENTS.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.icp import SurfaceCache, SurfaceDistance, SurfaceParams, run_icp, scene_cloud
from posereg.methods.verify import Silhouette, align_batch, distinct, surface_fitness

ICP_MODES = ("point", "plane")
CANDIDATES = 24  # default poses verified: every rotation hypothesis of a learned method
KEEP = 3  # default coarse poses refined with Open3D ICP
COARSE_POINTS = 128  # scene points the coarse stage aligns (all starts together)
COARSE_SCALES = (4.0, 2.0, 1.0)  # coarse stages' distances, × max_distance_mm
COARSE_ITERATIONS = 8  # nearest-neighbour + Kabsch steps per coarse stage
RANK_POINTS = 256  # scene points that rank the coarse poses (the picks' final ranking uses all of them)
FINE_SCALES = (1.0, 0.5)  # Open3D ICP distances × max_distance_mm: of every pick, then of the best pick
COARSE_SURFACE = SurfaceParams(n_samples=5000, voxel_rel=1.0 / 40.0)  # what the coarse stage aligns to
SILHOUETTE_SURFACE = SurfaceParams(n_samples=2000, voxel_rel=1.0 / 200.0)  # what is projected into the view
SILHOUETTE_RADIUS_PX = 5.0  # off the mask by this much or more: the full penalty
SILHOUETTE_WEIGHT = 4.0  # the silhouette term's weight against the truncated mean distance (÷ its cap)


class Refined(RegistrationMethod):
    """``method`` followed by verification + ICP; timings gain 'icp', matches are the inner method's."""

    def __init__(
        self,
        method: RegistrationMethod,
        mode: str = "point",
        max_distance_mm: float = 20.0,
        max_iterations: int = 30,
        surface: SurfaceParams = SurfaceParams(),
        candidates: int = CANDIDATES,
        keep: int = KEEP,
    ):
        if mode not in ICP_MODES:
            raise ValueError(f"ICP mode must be one of {ICP_MODES}, got {mode!r}")
        if candidates < 1 or keep < 1:
            raise ValueError(f"candidates and keep must be at least 1, got {candidates}, {keep}")
        self.candidates = int(candidates)
        self.keep = int(keep)
        self.method = method
        self.mode = mode
        self.max_distance_mm = float(max_distance_mm)
        self.max_iterations = max_iterations
        self.surfaces = SurfaceCache(surface)  # Open3D ICP and the ranking
        self.coarse_surfaces = SurfaceCache(COARSE_SURFACE)  # the coarse stage's correspondences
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
        d = self.max_distance_mm
        near, fine = self.coarse_surfaces.grid(model, max(COARSE_SCALES) * d), self.surfaces.index(model)
        rng = np.random.default_rng(0)  # the subset depends on the cloud only
        perm = rng.permutation(len(points))
        sub = points[perm[:COARSE_POINTS]]  # (≤128, 3)
        aligned = align_batch(near, sub, starts, tuple(s * d for s in COARSE_SCALES), COARSE_ITERATIONS)
        picks = [0]  # one start (RANSAC, FGR, ICP): nothing to rank
        if len(aligned) > 1:
            cost = self._cost(model, fine, view)
            order = np.argsort(cost(points[perm[:RANK_POINTS]], aligned), kind="stable")  # ties: better start
            picks = [order[i] for i in distinct(aligned[order], model.diameter)][: self.keep]
        surface = self.surfaces.get(model)
        d_pick, d_final = (s * d for s in FINE_SCALES)
        refined = np.stack(
            [run_icp(scene, surface, aligned[i], (d_pick,), self.mode, self.max_iterations)[0] for i in picks]
        )  # (k, 4, 4)
        # ties keep the better-ranked pick
        best = refined[0] if len(refined) == 1 else refined[int(np.argmin(cost(points, refined)))]
        T, _ = run_icp(scene, surface, best, (d_final,), self.mode, self.max_iterations)
        fitness = float(surface_fitness(fine, points, T[None], d)[0][0])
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

    def _cost(
        self, model: ObjectModel, fine: SurfaceDistance, view: View | None
    ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """What candidates are ranked by (lower is better): the scene points' mean distance to the surface
        truncated at max_distance_mm/2, over that cap, plus SILHOUETTE_WEIGHT × the silhouette excess
        when the view is known. The returned function maps scene points (P, 3) and poses (H, 4, 4) → (H,)."""
        tau = self.max_distance_mm / 2
        if view is None:
            return lambda pts, poses: surface_fitness(fine, pts, poses, tau)[1] / tau
        sil = Silhouette(view, self.max_distance_mm, SILHOUETTE_RADIUS_PX)
        cloud = self.silhouette_surfaces.get(model)
        samples, normals = np.asarray(cloud.points), np.asarray(cloud.normals)  # (S, 3) each, model frame

        def cost(pts: np.ndarray, poses: np.ndarray) -> np.ndarray:
            trunc = surface_fitness(fine, pts, poses, tau)[1] / tau  # (H,) in [0, 1]
            return trunc + SILHOUETTE_WEIGHT * sil.excess(samples, normals, poses)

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
