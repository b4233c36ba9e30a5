"""Source and target point clouds exactly as docs/DESIGN.md §2 (official-code defaults). Lengths in mm."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg._open3d import o3d
from posereg.errors import PoseregError

# 0.02·√2/2 m, the official code's voxel, in mm.
DEFAULT_VOXEL_MM = 20.0 * np.sqrt(2.0) / 2.0


@dataclass(frozen=True)
class CloudParams:
    """Cloud construction parameters; the defaults are the official code's."""

    n_source: int = 1024  # M
    n_target: int = 768  # N
    n_surface_samples: int = 4096
    voxel_mm: float = DEFAULT_VOXEL_MM
    erode_mask: bool = False  # LM / LM-O: 2×2 kernel, 2 iterations
    min_points: int = 10  # fewer valid depth pixels in the mask → the instance is unusable


def backproject(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels with mask and depth > 0 → camera-frame points (P, 3): x=(u−cx)z/fx, y=(v−cy)z/fy."""
    v, u = np.nonzero(np.asarray(mask, dtype=bool) & (depth_mm > 0))
    z = depth_mm[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1)


def pixel_colours(points: np.ndarray, K: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """The colour (P, 3) in [0, 1] of the pixel each camera-frame point (P, 3) projects into under K (3, 3),
    in the image rgb (H, W, 3) (uint8, or floats in [0, 1]); points off the image take the nearest border."""
    p = np.asarray(points, np.float64)
    uv = p[:, :2] / np.maximum(p[:, 2:3], 1e-9) * K[[0, 1], [0, 1]] + K[:2, 2]  # (P, 2)
    h, w = rgb.shape[:2]
    col = np.clip(np.rint(uv[:, 0]), 0, w - 1).astype(np.int64)
    row = np.clip(np.rint(uv[:, 1]), 0, h - 1).astype(np.int64)
    c = rgb[row, col, :3].astype(np.float64)  # (P, 3)
    return c / 255.0 if rgb.dtype == np.uint8 else c


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D voxel-grid downsampling (one averaged point per occupied voxel)."""
    if len(points) == 0:
        return points
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pcd.voxel_down_sample(float(voxel)).points)


def draw(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Draw exactly ``n`` points: without replacement when enough, else with replacement."""
    idx = rng.choice(len(points), n, replace=len(points) < n)
    return points[idx]


def _downsample_to(points: np.ndarray, n: int, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """Voxel-downsample then draw ``n``; if fewer than ``n`` survive, halve the voxel once."""
    down = voxel_downsample(points, voxel)
    if len(down) < n:
        down = voxel_downsample(points, voxel / 2.0)
    return draw(down, n, rng)


def erode(mask: np.ndarray) -> np.ndarray:
    """LM's mask erosion: 2×2 kernel, 2 iterations."""
    import cv2

    return cv2.erode(mask.astype(np.uint8), np.ones((2, 2), np.uint8), iterations=2) > 0


def target_cloud(
    depth_mm: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    object_size: float,
    rng: np.random.Generator,
    params: CloudParams = CloudParams(),
    where: str = "instance",
) -> np.ndarray:
    """Target cloud Y (N, 3) in the camera frame, mm.

    mask ∩ depth>0 → back-project → drop |z − median z| ≥ object_size → voxel → draw N.
    Raises PoseregError naming ``where`` when too few valid pixels remain.
    """
    m = erode(mask) if params.erode_mask else np.asarray(mask, dtype=bool)
    pts = backproject(depth_mm, m, K)
    if len(pts) < params.min_points:
        raise PoseregError(
            f"{where}: only {len(pts)} valid depth pixels inside the mask (need {params.min_points})"
        )
    z = pts[:, 2]
    pts = pts[np.abs(z - np.median(z)) < object_size]
    if len(pts) < params.min_points:
        raise PoseregError(f"{where}: only {len(pts)} points left after the median-depth outlier cut")
    return _downsample_to(pts, params.n_target, params.voxel_mm, rng).astype(np.float32)


def sample_mesh(mesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples (n, 3) on a ``trimesh.Trimesh`` with its unit face normals (n, 3).

    The one place the project samples a mesh surface (source clouds, the verification's surface, symmetry
    search), so every sampler draws alike for a given seed."""
    import trimesh

    pts, face_idx = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64), np.asarray(mesh.face_normals[face_idx], np.float64)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Area-weighted uniform samples (n, 3) on a triangle mesh, deterministic under ``rng``."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return sample_mesh(mesh, n, int(rng.integers(2**31 - 1)))[0]


def source_pool(
    vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, params: CloudParams = CloudParams()
):
    """Voxelised surface samples of the model (before drawing M); at least M points when possible."""
    pts = surface_samples(vertices, faces, params.n_surface_samples, rng)
    down = voxel_downsample(pts, params.voxel_mm)
    if len(down) < params.n_source:
        down = voxel_downsample(pts, params.voxel_mm / 2.0)
    return down.astype(np.float32)


def source_cloud(
    vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, params: CloudParams = CloudParams()
) -> np.ndarray:
    """Source cloud X (M, 3) in the model frame, mm: 4096 surface samples → voxel → draw M."""
    return draw(source_pool(vertices, faces, rng, params), params.n_source, rng)
