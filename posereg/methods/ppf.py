"""Drost et al.'s point pair features (PPF) via OpenCV's surface_matching (opencv-contrib).

An optional extra: ``pip install 'posereg[ppf]'`` installs opencv-contrib-python-headless, which
provides ``cv2.ppf_match_3d``. Without it, constructing :class:`PPFMethod` raises a one-line
PoseregError instead of an ImportError deep in a run.
"""

from __future__ import annotations

import time

import numpy as np

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.surface import invert, model_key, surface_cloud
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.global_features import FPFHParams, scene_features

PPF_MISSING = "ppf needs opencv-contrib-python-headless: pip install 'posereg[ppf]'"


def ppf_module():
    """``cv2.ppf_match_3d``, or a PoseregError saying how to install it."""
    try:
        import cv2

        return cv2.ppf_match_3d
    except (ImportError, AttributeError):
        raise PoseregError(PPF_MISSING) from None


def _with_normals(pcd: o3d.geometry.PointCloud) -> np.ndarray:
    """(P, 6) float32 [x, y, z, nx, ny, nz], the layout surface_matching expects."""
    return np.hstack([np.asarray(pcd.points), np.asarray(pcd.normals)]).astype(np.float32)


class PPFMethod(RegistrationMethod):
    """PPF voting (model hash table trained once per obj_id), best-voted pose kept, the others as candidates.

    Sampling and distance steps are relative to the model diameter, as in OpenCV; the score is the
    Open3D fitness of the pose on the scene at the feature voxel (comparable to fgr/ransac).
    """

    name = "ppf"

    def __init__(
        self,
        sampling_step: float = 0.05,  # × diameter, model subsampling and pair-distance quantisation
        scene_sample_step: float = 1.0 / 5.0,  # fraction of scene points used as reference points
        features: FPFHParams = FPFHParams(voxel_rel=1.0 / 20.0),  # scene normals and the score's voxel
    ):
        self._ppf = ppf_module()
        self.sampling_step = sampling_step
        self.scene_sample_step = scene_sample_step
        self.features = features
        self._detectors: dict[tuple, tuple] = {}

    def _detector(self, model: ObjectModel):
        key = model_key(model)
        if key not in self._detectors:
            p = self.features
            pcd = surface_cloud(model, p.voxel(model.diameter), p.n_samples, p.seed)
            det = self._ppf.PPF3DDetector(self.sampling_step, self.sampling_step)
            det.trainModel(_with_normals(pcd))
            self._detectors[key] = (det, pcd)
        return self._detectors[key]

    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        """Global: ``init`` is ignored."""
        t0 = time.perf_counter()
        det, surface = self._detector(model)  # trains the hash table on the first call per object
        t1 = time.perf_counter()
        scene = scene_features(target, model.diameter, self.features)
        t2 = time.perf_counter()
        poses = det.match(_with_normals(scene.pcd), self.scene_sample_step, self.sampling_step)
        ranked = [np.asarray(p.pose, np.float64).reshape(4, 4) for p in poses]  # model → camera, by votes
        T = ranked[0] if ranked else np.eye(4)
        ev = o3d.pipelines.registration.evaluate_registration(scene.pcd, surface, scene.voxel, invert(T))
        t3 = time.perf_counter()
        return RegistrationResult.from_pose(
            T,
            float(ev.fitness) if poses else 0.0,
            timings={"model": t1 - t0, "features": t2 - t1, "register": t3 - t2},
            candidates=np.stack(ranked) if ranked else None,  # (P, 4, 4) clustered poses, most votes first
        )
