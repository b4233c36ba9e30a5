"""Open3D's coloured ICP (Park et al. 2017) as the refinement after the +icp pick: measured, not shipped.

The issue asked whether ``registration_colored_icp`` pays as the refinement step. This wraps a verifying
method: its pose is refined once more by coloured ICP between the model's coloured surface samples and the
scene points coloured from the image (normals estimated on the scene). Where the view has no image or the
model no colour, the pose is the inner method's. bench/colour.py's ``--colour-icp`` row scores it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.geometry.colour import colours_at
from posereg.geometry.surface import SurfaceCache, SurfaceParams, model_key
from posereg.methods.base import RegistrationMethod, RegistrationResult, View

MAX_DISTANCE_MM = 10.0  # correspondences of the coloured ICP: the +icp pose is already within a few mm
ITERATIONS = 30


class ColourICP(RegistrationMethod):
    """``inner`` (a ``+icp`` method) followed by Open3D's coloured ICP at MAX_DISTANCE_MM."""

    def __init__(self, inner: RegistrationMethod):
        self.inner = inner
        self.name = f"{inner.name}+colour-icp"
        self.surfaces = SurfaceCache(SurfaceParams(n_samples=8000, voxel_rel=1.0 / 150.0))
        self._clouds: dict[tuple, o3d.geometry.PointCloud] = {}

    def _model_cloud(self, model: ObjectModel) -> o3d.geometry.PointCloud:
        """The model's surface samples with normals and their colours (model frame), once per model."""
        key = model_key(model)
        if key not in self._clouds:
            pcd = o3d.geometry.PointCloud(self.surfaces.get(model))
            assert model.colour is not None
            pts = np.asarray(pcd.points)
            pcd.colors = o3d.utility.Vector3dVector(
                colours_at(model.vertices, model.faces, model.colour, pts)
            )
            self._clouds[key] = pcd
        return self._clouds[key]

    def polish(self, model: ObjectModel, target: np.ndarray, res: RegistrationResult, view: View | None):
        """The inner result's pose refined by coloured ICP (unchanged without colour on both sides)."""
        if view is None or view.rgb is None or model.colour is None:
            return res
        pts = np.unique(np.asarray(target, np.float64), axis=0)  # (P, 3) camera frame
        K = view.K
        u = np.clip(np.rint(K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2]).astype(int), 0, view.rgb.shape[1] - 1)
        v = np.clip(np.rint(K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]).astype(int), 0, view.rgb.shape[0] - 1)
        rgb = np.asarray(view.rgb)[v, u].astype(np.float64)
        rgb = rgb / 255.0 if np.asarray(view.rgb).dtype == np.uint8 else rgb
        scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        scene.colors = o3d.utility.Vector3dVector(rgb)
        scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * MAX_DISTANCE_MM, max_nn=30))
        scene.orient_normals_towards_camera_location(np.zeros(3))
        reg = o3d.pipelines.registration
        try:
            out = reg.registration_colored_icp(
                self._model_cloud(model),
                scene,
                MAX_DISTANCE_MM,
                res.transformation,
                reg.TransformationEstimationForColoredICP(),
                reg.ICPConvergenceCriteria(max_iteration=ITERATIONS),
            )
        except RuntimeError:  # too few correspondences: keep the inner pose
            return res
        if out.fitness <= 0:
            return res
        return RegistrationResult.from_pose(
            np.asarray(out.transformation), res.fitness or 0.0, score=res.score, timings=res.timings
        )

    def register(self, model, target, init=None, view=None) -> RegistrationResult:
        return self.polish(model, target, self.inner.register(model, target, init, view), view)

    def register_batch(
        self,
        models: Sequence[ObjectModel],
        targets: Sequence[np.ndarray],
        inits: Sequence[np.ndarray | None] | None = None,
        views: Sequence[View | None] | None = None,
    ) -> list[RegistrationResult]:
        views = list(views) if views is not None else [None] * len(models)
        out = self.inner.register_batch(models, targets, inits, views)
        return [self.polish(m, y, r, v) for m, y, r, v in zip(models, targets, out, views, strict=True)]

    @property
    def config(self):
        """The inner verification's config: bench and pipeline read its colour weight from here."""
        return self.inner.config
