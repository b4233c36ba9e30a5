"""ICP refinement that composes with any registration method (DESIGN.md §4).

``Refined(method)`` runs the method, then Open3D ICP (point-to-point, 20 mm, as the official code;
or point-to-plane on the mesh normals) initialised with its pose. Batched methods stay batched:
the inner :meth:`register_batch` runs first, ICP per instance after. The score becomes the ICP
fitness (inlier fraction of the target within ``max_distance_mm``), comparable across methods.

Verification (``candidates`` K > 1): a method that returns ranked alternative poses (the learned methods:
one per rotation hypothesis) gets ICP from each of its first K, and the refined pose with the highest ICP
fitness (then lowest inlier RMSE) is kept. On a `prepare synth` test split the `cpu` DCP-MN's own pick
was within ICP's reach less often than its 2nd/3rd (R < 10° after ICP: 44 % from the pick, 53 % from
the best of 3, 69 % from the best hypothesis; docs/EXPERIMENTS.md). Methods with one pose are unaffected.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.methods.base import RegistrationMethod, RegistrationResult
from posereg.methods.icp import SurfaceCache, SurfaceParams, run_icp, scene_cloud

ICP_MODES = ("point", "plane")


class Refined(RegistrationMethod):
    """``method`` followed by ICP; timings gain 'icp', matches (and match_points) are the inner method's."""

    def __init__(
        self,
        method: RegistrationMethod,
        mode: str = "point",
        max_distance_mm: float = 20.0,
        max_iterations: int = 30,
        surface: SurfaceParams = SurfaceParams(),
        candidates: int = 3,
    ):
        if mode not in ICP_MODES:
            raise ValueError(f"ICP mode must be one of {ICP_MODES}, got {mode!r}")
        if candidates < 1:
            raise ValueError(f"candidates must be at least 1, got {candidates}")
        self.candidates = int(candidates)
        self.method = method
        self.mode = mode
        self.max_distance_mm = float(max_distance_mm)
        self.max_iterations = max_iterations
        self.surfaces = SurfaceCache(surface)
        self.name = f"{method.name}+icp" + ("-plane" if mode == "plane" else "")

    def refine(
        self, model: ObjectModel, target: np.ndarray, coarse: RegistrationResult
    ) -> RegistrationResult:
        """ICP from ``coarse``'s pose, or from each of its first ``candidates`` poses, keeping the best."""
        t0 = time.perf_counter()
        scene, _ = scene_cloud(target)
        starts = [coarse.transformation]
        if coarse.candidates is not None and self.candidates > 1:
            starts += list(coarse.candidates[1 : self.candidates])  # the first candidate is the pose itself
        surface = self.surfaces.get(model)
        distances, best = (self.max_distance_mm,), None
        for init in starts:
            T_i, res_i = run_icp(scene, surface, init, distances, self.mode, self.max_iterations)
            key = (res_i.fitness, -res_i.inlier_rmse)
            if best is None or key > best[0]:  # ties keep the earlier (better-ranked) start
                best = (key, T_i, res_i)
        _, T, res = best
        dt = time.perf_counter() - t0
        return RegistrationResult(
            R=T[:3, :3].copy(),
            t=T[:3, 3].copy(),
            score=float(res.fitness),
            matches=coarse.matches,
            match_points=coarse.match_points,
            fitness=float(res.fitness),
            timings={**coarse.timings, "icp": coarse.timings.get("icp", 0.0) + dt},
        )

    def register(
        self, model: ObjectModel, target: np.ndarray, init: np.ndarray | None = None
    ) -> RegistrationResult:
        return self.refine(model, target, self.method.register(model, target, init))

    def register_batch(
        self,
        models: Sequence[ObjectModel],
        targets: Sequence[np.ndarray],
        inits: Sequence[np.ndarray | None] | None = None,
    ) -> list[RegistrationResult]:
        coarse = self.method.register_batch(models, targets, inits)
        return [self.refine(m, y, c) for m, y, c in zip(models, targets, coarse, strict=True)]
