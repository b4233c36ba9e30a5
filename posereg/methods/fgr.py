"""FPFH + Fast Global Registration (Zhou et al. 2016, Open3D), a global baseline that needs no init."""

from __future__ import annotations

import time

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.global_features import FPFHParams, ModelFeatureCache
from posereg.methods.ransac import result_of

_REG = o3d.pipelines.registration


class FGRMethod(RegistrationMethod):
    """FPFH correspondences + FGR's robust (Geman-McClure, graduated) alignment, scene → model.

    FGR keeps only mutual feature matches that pass its tuple test; between a sparse partial view and
    a complete model few survive (Open3D's default tuple_scale 0.95 left the identity on every
    rendered test view here), hence the looser 0.9 and 2-voxel distance. Expect a weak baseline.
    """

    name = "fgr"

    def __init__(
        self,
        features: FPFHParams = FPFHParams(),
        distance_rel: float = 2.0,
        tuple_scale: float = 0.9,
        iterations: int = 64,
        seed: int = 0,
    ):
        self.features = ModelFeatureCache(features)
        self.seed = seed  # FGR's tuple test samples with Open3D's global generator
        self.distance_rel = distance_rel
        self.tuple_scale = tuple_scale
        self.iterations = iterations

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
        option = _REG.FastGlobalRegistrationOption(
            use_absolute_scale=True,
            maximum_correspondence_distance=dist,
            tuple_scale=self.tuple_scale,
            iteration_number=self.iterations,
        )
        o3d.utility.random.seed(self.seed)  # the same pair gives the same pose, whatever ran before
        res = _REG.registration_fgr_based_on_feature_matching(
            scene.pcd, src.pcd, scene.fpfh, src.fpfh, option
        )
        # FGR leaves fitness/correspondences empty: evaluate the pose at the inlier distance.
        ev = _REG.evaluate_registration(scene.pcd, src.pcd, dist, res.transformation)
        t2 = time.perf_counter()
        return result_of(res.transformation, ev, scene, src, {"features": t_features, "register": t2 - t1})
