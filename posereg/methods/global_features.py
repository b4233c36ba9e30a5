"""FPFH features (Open3D) for the global classical methods (fgr, ransac), sized by the object diameter.

The model side is a voxelised surface sample with its mesh normals (cached per obj_id and voxel);
the scene side is the shared target cloud with normals estimated from the points and oriented
towards the camera, so both normal fields point out of the object where it is seen. FPFH compares
neighbourhood histograms, so both sides need the same density: the voxel is a fraction of the
diameter but never finer than the scene's point spacing (the shared target cloud is voxelised for
the network, ~7–14 mm apart).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.geometry.surface import model_key, scene_cloud, surface_cloud


@dataclass(frozen=True)
class FPFHParams:
    """Feature scales as multiples of the voxel; the finest voxel is ``voxel_rel`` × diameter."""

    voxel_rel: float = 1.0 / 40.0
    normal_radius: float = 2.0  # × voxel
    feature_radius: float = 5.0  # × voxel
    max_nn_normal: int = 30
    max_nn_feature: int = 100
    n_samples: int = 20000
    seed: int = 0

    def voxel(self, diameter: float, spacing: float = 0.0) -> float:
        """``voxel_rel`` × diameter × √2^k with the smallest k ≥ 0 that reaches ``spacing``.

        Quantised so that a model has only a few cached feature clouds, whatever the scenes.
        """
        base = self.voxel_rel * float(diameter)
        k = max(0, math.ceil(2.0 * math.log2(max(spacing, 1e-9) / base) - 1e-9)) if spacing > base else 0
        return base * math.sqrt(2.0) ** k


@dataclass
class Featured:
    """A cloud with its FPFH features (33, P) and, for scenes, indices into the target array (P,)."""

    pcd: o3d.geometry.PointCloud
    fpfh: o3d.pipelines.registration.Feature
    voxel: float
    index: np.ndarray | None = None


def compute_fpfh(
    pcd: o3d.geometry.PointCloud, voxel: float, p: FPFHParams
) -> o3d.pipelines.registration.Feature:
    """Open3D FPFH over a hybrid radius/kNN neighbourhood of ``feature_radius`` voxels."""
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=p.feature_radius * voxel, max_nn=p.max_nn_feature)
    return o3d.pipelines.registration.compute_fpfh_feature(pcd, search)


def scene_features(target: np.ndarray, diameter: float, p: FPFHParams) -> Featured:
    """Distinct target points (voxelised only if finer than the feature voxel), normals, FPFH."""
    pcd, idx = scene_cloud(target)
    spacing = float(np.median(np.asarray(pcd.compute_nearest_neighbor_distance()))) if len(idx) > 1 else 0.0
    voxel = p.voxel(diameter, spacing)
    pcd.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius * voxel, max_nn=p.max_nn_normal)
    )
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return Featured(pcd, compute_fpfh(pcd, voxel, p), voxel, idx)


class ModelFeatureCache:
    """Per-model voxelised surface with mesh normals and its FPFH, built once per (obj_id, voxel)."""

    def __init__(self, params: FPFHParams = FPFHParams()):
        self.params = params
        self._cache: dict[tuple, Featured] = {}

    def get(self, model: ObjectModel, voxel: float) -> Featured:
        key = (*model_key(model), round(voxel, 6))
        if key not in self._cache:
            p = self.params
            pcd = surface_cloud(model, voxel, p.n_samples, p.seed)
            self._cache[key] = Featured(pcd, compute_fpfh(pcd, voxel, p), voxel)
        return self._cache[key]

    def pair(self, model: ObjectModel, target: np.ndarray) -> tuple[Featured, Featured, float]:
        """The target's and the model's features at the target's voxel, and the seconds they took: what a
        global method (FGR, RANSAC) matches."""
        t0 = time.perf_counter()
        scene = scene_features(target, model.diameter, self.params)
        return scene, self.get(model, scene.voxel), time.perf_counter() - t0
