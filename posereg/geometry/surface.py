"""The model surface every verifying method shares: dense samples with normals, nearest-sample lookups
(a KD-tree, or a voxel table for the many small steps of the coarse stage), a per-model cache of them
(kept on disk by :mod:`posereg.diskcache`), and the scene cloud of a target. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg import diskcache
from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.geometry.clouds import sample_mesh


@dataclass(frozen=True)
class SurfaceParams:
    """How densely the model surface is sampled for ICP (lengths relative to the diameter)."""

    n_samples: int = 20000
    voxel_rel: float = 1.0 / 100.0  # ≈ 1 mm on a 100 mm object: point-to-point ICP error ≪ 5 mm
    seed: int = 0


def model_key(model: ObjectModel) -> tuple:
    """Cache key of a model: obj_id plus a cheap fingerprint (two meshes may share an obj_id in tests)."""
    return (model.obj_id, len(model.vertices), len(model.faces), float(np.asarray(model.vertices).sum()))


def sample_surface(model: ObjectModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples (n, 3) mm with the mesh's unit face normals (n, 3)."""
    return sample_mesh(model.trimesh(), n, seed)


def surface_cloud(model: ObjectModel, voxel_mm: float, n: int, seed: int) -> o3d.geometry.PointCloud:
    """Voxelised model surface with normals (Open3D averages the normals in each voxel)."""
    pts, nrm = sample_surface(model, n, seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    pcd = pcd.voxel_down_sample(float(voxel_mm))
    pcd.normalize_normals()
    return pcd


class SurfaceDistance:
    """Nearest model-surface sample of query points (model frame, mm), from a KD-tree built once."""

    def __init__(self, samples: np.ndarray):
        self.samples = np.asarray(samples, np.float64)  # (S, 3) model frame, mm
        self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.samples.astype(np.float32)))
        self._nns.knn_index()

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """points (Q, 3) model frame → index of the nearest sample of each (Q,)."""
        idx, _ = self._nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)), 1)
        return idx.numpy()[:, 0]

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (..., 3) model frame → index of the nearest sample (...) and its distance (...), mm."""
        idx = self.nearest(points.reshape(-1, 3)).reshape(points.shape[:-1])
        return idx, np.linalg.norm(self.samples[idx] - points, axis=-1)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (..., 3) model frame → nearest samples (..., 3) and their distances (...), mm."""
        idx, d = self.lookup(points)
        return self.samples[idx], d


class SurfaceGrid:
    """Nearest model-surface sample of query points by table lookup: a voxel grid over the samples' box
    grown by ``margin_mm``, each cell holding the sample nearest its centre (exact search, once).

    A lookup costs a few array operations instead of a KD-tree descent, which pays for the many small steps
    of the coarse stage (methods/verify.py). The returned distance is the exact one to the looked-up
    sample, so it overestimates the true nearest distance by at most the cell diagonal.
    Points outside the grid are farther than ``margin_mm`` from every sample: distance ∞, no correspondence.
    """

    def __init__(
        self, samples: np.ndarray, margin_mm: float, max_cells: int = 1 << 18, table: np.ndarray | None = None
    ):
        """table: a previously built lookup table of the same samples and margin (from the disk cache)."""
        self.samples = np.asarray(samples, np.float64)  # (S, 3) model frame, mm
        self.lo = self.samples.min(0) - margin_mm  # (3,) grid corner
        extent = self.samples.max(0) + margin_mm - self.lo  # (3,)
        self.cell = float(np.cbrt(np.prod(extent) / max_cells))  # cell edge, mm
        self.shape = np.maximum(np.ceil(extent / self.cell).astype(np.int64), 1)  # (3,) cells per axis
        self.reused = table is not None and len(table) == int(np.prod(self.shape))
        self.reused = self.reused and int(table.min()) >= 0 and int(table.max()) < len(self.samples)
        if self.reused:  # a table of these samples: every cell names one of them
            self.table = np.asarray(table, np.int64)
            return
        axes = [self.lo[i] + self.cell * (np.arange(self.shape[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)  # (C, 3), C ≤ ~max_cells
        self.table = SurfaceDistance(self.samples).nearest(centres)  # (C,) sample index per cell, flat

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (..., 3) model frame → index of the looked-up sample (...) and its distance (...), mm
        (∞ outside the grid)."""
        p = points.reshape(-1, 3)  # (Q, 3)
        ijk = np.floor((p - self.lo) / self.cell).astype(np.int64)  # (Q, 3)
        inside = ((ijk >= 0) & (ijk < self.shape)).all(1)  # (Q,)
        ijk = np.minimum(np.maximum(ijk, 0), self.shape - 1)
        idx = self.table[(ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]]  # (Q,)
        d = np.linalg.norm(self.samples[idx] - p, axis=1)  # (Q,)
        d[~inside] = np.inf
        return idx.reshape(points.shape[:-1]), d.reshape(points.shape[:-1])

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (..., 3) model frame → looked-up samples (..., 3) and their distances (...), mm."""
        idx, d = self.lookup(points)
        return self.samples[idx], d


SURFACE_ARRAYS: dict[str, diskcache.Shape] = {"points": ("n", 3), "normals": ("n", 3)}  # a disk entry


class SurfaceCache:
    """Per-model dense surface clouds and lookup grids, built once per model (the expensive part of a
    call) and kept on disk by :mod:`posereg.diskcache`, so the next process on the same mesh loads them."""

    def __init__(self, params: SurfaceParams = SurfaceParams()):
        self.params = params
        self._clouds: dict[tuple, o3d.geometry.PointCloud] = {}
        self._index: dict[tuple, SurfaceDistance] = {}
        self._grid: dict[tuple, SurfaceGrid] = {}
        self._hash: dict[tuple, str] = {}

    def _mesh(self, model: ObjectModel) -> str:
        key = model_key(model)
        if key not in self._hash:
            self._hash[key] = diskcache.mesh_hash(model.vertices, model.faces)
        return self._hash[key]

    def get(self, model: ObjectModel) -> o3d.geometry.PointCloud:
        key = model_key(model)
        if key not in self._clouds:
            p = self.params
            voxel = p.voxel_rel * model.diameter
            spec = (p.n_samples, p.seed, float(voxel))
            stored = diskcache.load("surface", self._mesh(model), spec, SURFACE_ARRAYS)
            if stored is not None:
                pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(stored["points"]))
                pcd.normals = o3d.utility.Vector3dVector(stored["normals"])
            else:
                pcd = surface_cloud(model, voxel, p.n_samples, p.seed)
                arrays = {"points": np.asarray(pcd.points), "normals": np.asarray(pcd.normals)}
                diskcache.save("surface", self._mesh(model), spec, arrays)
            self._clouds[key] = pcd
        return self._clouds[key]

    def index(self, model: ObjectModel) -> SurfaceDistance:
        """Nearest-neighbour index of :meth:`get`'s points, built once (candidate verification)."""
        key = model_key(model)
        if key not in self._index:
            self._index[key] = SurfaceDistance(np.asarray(self.get(model).points))
        return self._index[key]

    def grid(self, model: ObjectModel, margin_mm: float) -> SurfaceGrid:
        """Lookup-table form of :meth:`get`'s points out to ``margin_mm``, built once (coarse alignment)."""
        key = (*model_key(model), float(margin_mm))
        if key not in self._grid:
            points = np.asarray(self.get(model).points)
            p = self.params
            spec = (p.n_samples, p.seed, float(p.voxel_rel * model.diameter), float(margin_mm))
            stored = diskcache.load("grid", self._mesh(model), spec, {"table": (None,)})
            grid = SurfaceGrid(points, margin_mm, table=None if stored is None else stored["table"])
            if not grid.reused:
                diskcache.save("grid", self._mesh(model), spec, {"table": grid.table.astype(np.int32)})
            self._grid[key] = grid
        return self._grid[key]


def scene_cloud(target: np.ndarray) -> tuple[o3d.geometry.PointCloud, np.ndarray]:
    """Open3D cloud of the distinct target points; also their indices into ``target`` (P,).

    target_cloud draws with replacement when few points survive; duplicates add nothing to a
    registration and make normal estimation degenerate.
    """
    _, idx = np.unique(np.asarray(target, np.float64), axis=0, return_index=True)
    idx = np.sort(idx)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, np.float64)[idx]))
    return pcd, idx


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out
