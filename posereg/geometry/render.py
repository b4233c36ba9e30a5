"""CPU depth rendering with Open3D's RaycastingScene (no OpenGL/EGL context needed).

Used by the synthetic generator and by VSD. Depth is the z coordinate in the camera frame, in mm;
0 where no surface is hit. Pixel (u, v) is sampled at image coordinates (u, v): the convention of K in BOP
and OpenCV (pixel centres at integers), the one ``clouds.backproject`` inverts, so a back-projected render
lies on the mesh (a half-pixel shift would put it ~0.4 mm off at 0.7 m). :class:`MeshHits` says which
triangle of one mesh rays hit and where in it, so that a surface's colour can be looked up per pixel
(:meth:`posereg.geometry.colour.SurfaceColour.at`), as a rasteriser would.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from posereg._open3d import o3d


def _pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for every pixel centre: (H, W, 3) float32."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


class DepthRenderer:
    """Ray-cast several posed meshes at once; returns depth and the index of the mesh hit per pixel."""

    def __init__(self, K: np.ndarray, width: int, height: int):
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self._dirs = _pixel_rays(self.K, self.width, self.height)

    @property
    def rays(self) -> np.ndarray:
        """Camera-frame ray direction of every pixel, z = 1 (so a hit is ``depth × ray``): (H, W, 3)."""
        return self._dirs

    def _cast(self, meshes, poses) -> dict:
        scene = o3d.t.geometry.RaycastingScene()
        ids = []
        for (V, F), (R, t) in zip(meshes, poses, strict=True):
            R64 = np.asarray(R, dtype=np.float64)
            Vc = np.asarray(V, dtype=np.float64) @ R64.T + np.asarray(t).reshape(1, 3)  # (V, 3) camera frame
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(Vc.astype(np.float32))
            m.triangle.indices = o3d.core.Tensor(np.asarray(F, dtype=np.int32))
            ids.append(scene.add_triangles(m))
        H, W = self.height, self.width
        rays = np.concatenate([np.zeros((H, W, 3), np.float32), self._dirs], axis=-1)
        ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        t_hit = ans["t_hit"].numpy()  # ray parameter = z because every direction has z = 1
        hit = np.isfinite(t_hit)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        lut = np.full(max(ids, default=0) + 1, -1, np.int32)
        for i, g in enumerate(ids):
            lut[g] = i
        label = np.full((H, W), -1, np.int32)
        label[hit] = lut[gid[hit]]
        return {
            "depth": np.where(hit, t_hit, 0.0).astype(np.float32),
            "label": label,
            "normals": ans["primitive_normals"].numpy().astype(np.float32),
        }

    def render(
        self,
        meshes: Sequence[tuple[np.ndarray, np.ndarray]],
        poses: Sequence[tuple[np.ndarray, np.ndarray]],
    ) -> tuple[np.ndarray, np.ndarray]:
        """meshes: [(vertices (V,3) mm, faces (F,3))], poses: [(R, t mm)] model→camera.

        Returns depth (H, W) float32 mm (0 = miss) and label (H, W) int32 (-1 = miss, else mesh index).
        """
        out = self._cast(meshes, poses)
        return out["depth"], out["label"]

    def render_normals(
        self,
        meshes: Sequence[tuple[np.ndarray, np.ndarray]],
        poses: Sequence[tuple[np.ndarray, np.ndarray]],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`render`, plus camera-frame unit normals (H, W, 3) of the surface hit."""
        out = self._cast(meshes, poses)
        return out["depth"], out["label"], out["normals"]


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """Depth (H, W) in mm of one mesh at pose (R, t); 0 where the object is absent."""
    depth, _ = DepthRenderer(K, width, height).render([(vertices, faces)], [(R, t)])
    return depth


class MeshHits:
    """One mesh in its own frame, its ray-casting scene built once: which triangle rays hit, and where."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
        )

    def hit(self, origins: np.ndarray, dirs: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays origins (N, 3), dirs (N, 3) → the first triangle hit (N,) int64 and its barycentric (u, v)
        (N, 2): point = (1 − u − v)·a + u·b + v·c. A ray that misses (a silhouette pixel, by rounding) takes
        the triangle closest to its ``points`` (N, 3): where another mesh of the same surface saw it."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)  # (N, 6)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        prim = ans["primitive_ids"].numpy().astype(np.int64)  # (N,)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)  # (N, 2)
        miss = ~np.isfinite(ans["t_hit"].numpy())
        if miss.any():
            near = self._scene.compute_closest_points(o3d.core.Tensor(points[miss].astype(np.float32)))
            prim[miss] = near["primitive_ids"].numpy().astype(np.int64)
            uv[miss] = near["primitive_uvs"].numpy()
        return prim, uv
