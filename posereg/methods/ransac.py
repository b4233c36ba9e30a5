"""FPFH + RANSAC global registration (Open3D), the classical baseline that needs no init.

Runs scene → model on FPFH correspondences and inverts (see :mod:`posereg.methods.icp`). Open3D's
RANSAC draws from its global generator, re-seeded before every call; its parallel threads share that
generator, so a result depends only on the inputs and ``seed`` when Open3D runs one thread
(``OMP_NUM_THREADS=1``; Open3D issue #7475): at two, a few poses in a hundred differ between runs.
"""

from __future__ import annotations

import time

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.geometry.surface import invert
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.global_features import Featured, FPFHParams, ModelFeatureCache

_REG = o3d.pipelines.registration


def matches_of(
    res: _REG.RegistrationResult, scene: Featured, model: Featured
) -> tuple[np.ndarray, np.ndarray]:
    """Open3D correspondences (scene, model) → matches (K, 2) [model index, target-array index] and
    match_points (K, 2, 3) mm [model point (model frame), target point (camera frame)]."""
    c = np.asarray(res.correspondence_set, dtype=np.int64).reshape(-1, 2)  # (K, 2) scene, model
    matches = np.stack([c[:, 1], scene.index[c[:, 0]]], axis=1) if len(c) else np.zeros((0, 2), np.int64)
    points = np.stack(
        [np.asarray(model.pcd.points)[c[:, 1]], np.asarray(scene.pcd.points)[c[:, 0]]], axis=1
    ).reshape(-1, 2, 3)
    return matches, points


def result_of(
    T_cam_to_model: np.ndarray, res: _REG.RegistrationResult, scene: Featured, model: Featured, timings: dict
) -> RegistrationResult:
    """Package an Open3D scene→model result as a model→camera :class:`RegistrationResult`."""
    T = invert(np.asarray(T_cam_to_model, np.float64))
    matches, points = matches_of(res, scene, model)
    return RegistrationResult.from_pose(
        T, float(res.fitness), matches=matches, match_points=points, timings=timings
    )


class RANSACMethod(RegistrationMethod):
    """FPFH feature matching + RANSAC (3-point samples, edge-length and distance checkers)."""

    name = "ransac"

    def __init__(
        self,
        features: FPFHParams = FPFHParams(),
        distance_rel: float = 1.0,  # inlier distance, × voxel
        max_iterations: int = 100_000,
        confidence: float = 0.999,
        mutual_filter: bool = False,
        seed: int = 0,
    ):
        self.features = ModelFeatureCache(features)
        self.distance_rel = distance_rel
        self.max_iterations = max_iterations
        self.confidence = confidence
        self.mutual_filter = mutual_filter
        self.seed = seed

    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        """Global: ``init`` is ignored."""
        scene, src, t_features = self.features.pair(model, target)
        t1 = time.perf_counter()
        dist = self.distance_rel * scene.voxel
        o3d.utility.random.seed(self.seed)
        res = _REG.registration_ransac_based_on_feature_matching(
            scene.pcd,
            src.pcd,
            scene.fpfh,
            src.fpfh,
            self.mutual_filter,
            dist,
            _REG.TransformationEstimationPointToPoint(False),
            3,
            [
                _REG.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                _REG.CorrespondenceCheckerBasedOnDistance(dist),
            ],
            _REG.RANSACConvergenceCriteria(self.max_iterations, self.confidence),
        )
        t2 = time.perf_counter()
        return result_of(res.transformation, res, scene, src, {"features": t_features, "register": t2 - t1})
