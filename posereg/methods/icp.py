"""ICP on Open3D and the `icp` baseline (the model surface it aligns to: :mod:`posereg.geometry.surface`).

ICP runs *scene → model* and the pose is inverted at the end: every point of a partial view has a
counterpart on the complete model, while half of the model is never seen. Fitness is then Open3D's
inlier fraction of the scene cloud, the definition :class:`RegistrationResult` documents, and
point-to-plane can use the exact mesh normals of the model.
"""

from __future__ import annotations

import time

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.surface import (
    SurfaceCache,
    SurfaceParams,
    invert,
    scene_cloud,
)
from posereg.methods.base import (
    FRONT_OFFSET_REL,
    RegistrationMethod,
    RegistrationResult,
    View,
    hypothesis_rotations,
    placed_starts,
)
from posereg.methods.config import VerifyConfig
from posereg.methods.verify import align_batch, surface_fitness

_REG = o3d.pipelines.registration


def run_icp(
    scene: o3d.geometry.PointCloud,
    surface: o3d.geometry.PointCloud,
    init_model_to_cam: np.ndarray,
    distances_mm: tuple[float, ...],
    mode: str = "point",
    max_iterations: int = 30,
) -> tuple[np.ndarray, _REG.RegistrationResult | None]:
    """Coarse-to-fine ICP (one stage per distance) → the model→camera pose and the result of the stage
    that gave it: the last stage with support (≥ 3 correspondences), so its fitness describes the
    returned pose. None (and the start pose) when no stage found any support."""
    if mode == "point":
        estimation = _REG.TransformationEstimationPointToPoint()
    elif mode == "plane":
        estimation = _REG.TransformationEstimationPointToPlane()
    else:
        raise ValueError(f"ICP mode must be 'point' or 'plane', got {mode!r}")
    criteria = _REG.ICPConvergenceCriteria(
        relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iterations
    )
    T = invert(np.asarray(init_model_to_cam, np.float64))  # camera → model
    assert distances_mm, "distances_mm must not be empty"
    kept = None
    for dist in distances_mm:
        res = _REG.registration_icp(scene, surface, float(dist), T, estimation, criteria)
        if len(res.correspondence_set) >= 3:  # keep the last pose that had support
            T, kept = np.asarray(res.transformation), res
    return invert(T), kept


def surface_centroid(surface: o3d.geometry.PointCloud) -> np.ndarray:
    """(3,) model frame, mm: the centroid of the dense surface samples ICP aligns to, where its starts turn
    the model about and put :func:`~posereg.methods.base.centre_behind` the target."""
    return np.asarray(surface.points).mean(0)


def centroid_init(
    model: ObjectModel,
    surface: o3d.geometry.PointCloud,
    target: np.ndarray,
    depth_offset_rel: float = FRONT_OFFSET_REL,
) -> np.ndarray:
    """Identity rotation; the model centroid at :func:`~posereg.methods.base.centre_behind` the target
    centroid (the paper's ICP baseline, corrected for seeing only the front)."""
    identity = np.eye(3)[None]  # (1, 3, 3)
    return placed_starts(identity, surface_centroid(surface), target, model.diameter, depth_offset_rel)[0]


class ICPMethod(RegistrationMethod):
    """ICP from the given init, else from the centroid init (or from 24 rotations of it), coarse to fine.

    The schedule shrinks the correspondence distance from ``schedule_rel[0]``·diameter; the last
    stage's fitness is the score. With ``hypotheses=24`` the model is also turned by each cube-group
    rotation about its centre at the centroid init, every start is aligned at once by point-to-plane steps
    (:func:`~posereg.methods.verify.align_batch`, voxel-table lookups) and all 24 poses come back as
    ``candidates``, best fitness first: the rotation hypotheses of the learned methods without a network,
    what their ``+icp`` rows owe to the hypotheses and the verification alone (BENCHMARKS.md). That alignment
    runs ``verify.coarse_iterations`` steps on ``verify.coarse_points`` scene points at
    ``verify.starts_scales_rel`` × diameter (:class:`~posereg.methods.config.VerifyConfig`).
    """

    name = "icp"

    def __init__(
        self,
        schedule_rel: tuple[float, ...] = (0.25, 0.1, 0.05),
        mode: str = "point",
        max_iterations: int = 30,
        depth_offset_rel: float = FRONT_OFFSET_REL,
        surface: SurfaceParams = SurfaceParams(),
        hypotheses: int = 1,
        verify: VerifyConfig = VerifyConfig(),
    ):
        self.schedule_rel = tuple(schedule_rel)
        self.depth_offset_rel = depth_offset_rel
        self.mode = mode
        self.max_iterations = max_iterations
        self.surfaces = SurfaceCache(surface)
        self.rotations = hypothesis_rotations(hypotheses)  # (H, 3, 3)
        self.default_candidates = len(self.rotations)
        self.verify = verify

    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        t0 = time.perf_counter()
        surface = self.surfaces.get(model)
        scene, idx = scene_cloud(target)
        t1 = time.perf_counter()
        if init is None and len(self.rotations) > 1:
            return self._register_starts(model, surface, np.asarray(scene.points), t1 - t0)
        distances = tuple(r * model.diameter for r in self.schedule_rel)
        T0 = (
            centroid_init(model, surface, target, self.depth_offset_rel)
            if init is None
            else np.asarray(init, np.float64)
        )
        T, res = run_icp(scene, surface, T0, distances, self.mode, self.max_iterations)
        if res is None:
            raise PoseregError(
                f"ICP found no correspondences within {max(distances):.0f} mm of the start pose "
                "(a wrong --init, K, depth scale or model units?)"
            )
        t2 = time.perf_counter()
        return RegistrationResult.from_pose(
            T, float(res.fitness), timings={"model": t1 - t0, "register": t2 - t1}
        )

    def _register_starts(
        self,
        model: ObjectModel,
        surface: o3d.geometry.PointCloud,
        points: np.ndarray,
        model_s: float,
    ) -> RegistrationResult:
        """Every rotation hypothesis about the model centre, at the centroid init, aligned together."""

        t1 = time.perf_counter()
        centre = surface_centroid(surface)  # (3,) model frame
        # (H, 4, 4): every rotation about the centre, the centre behind the scene points' centroid
        starts = placed_starts(self.rotations, centre, points, model.diameter, self.depth_offset_rel)
        normals = np.asarray(surface.normals)  # (S, 3)
        cfg = self.verify
        distances = tuple(r * model.diameter for r in cfg.starts_scales_rel)
        grid = self.surfaces.grid(model, max(distances))
        sub = points[np.random.default_rng(0).permutation(len(points))[: cfg.coarse_points]]  # (≤ 128, 3)
        poses = align_batch(grid, normals, sub, starts, distances, cfg.coarse_iterations, config=cfg)
        fit = surface_fitness(self.surfaces.index(model), points, poses, distances[-1])[0]  # (H,)
        order = np.argsort(-fit, kind="stable")  # best first; ties keep the hypothesis order
        return RegistrationResult.from_pose(
            poses[order[0]],
            float(fit[order[0]]),
            timings={"model": model_s, "register": time.perf_counter() - t1},
            candidates=poses[order],
        )
