"""Symmetries of a mesh found from its surface: continuous axes and discrete rotations, as BOP annotates.

A rigid motion S (about the surface centroid c: S x = R (x − c) + c) is a symmetry when every one of
``n_samples`` area-weighted surface samples, moved by S, lies within ``tolerance`` × diameter of the surface
(exact point-to-triangle distances, Open3D ``RaycastingScene``). Candidate axes: principal axes of inertia,
dominant face-normal directions and their cross products (a cube's inertia is isotropic, its face normals
are not). About each axis: a continuous symmetry (several incommensurate angles must all pass), else n-fold
rotations (n = 2…12). The discrete set is closed under composition, minus the rotations a continuous axis
covers, as in BOP's files (a cylinder: one continuous axis plus one 180° flip). Output, as models_info.json:
``symmetries_continuous`` [{"axis": [3], "offset": [3] mm}], ``symmetries_discrete`` [row-major 4×4, t mm].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from posereg._open3d import o3d
from posereg.geometry.clouds import sample_mesh
from posereg.geometry.transforms import axis_angle, diameter_of, kabsch

TOLERANCE = 0.02  # × diameter: the largest distance off the surface a symmetry may move any sample
_CONTINUOUS_ANGLES = (23.0, 61.0, 97.0, 151.0)  # degrees, no common divisor with the n-fold steps
_MAX_FOLD = 12
_PROBE = 200  # samples a candidate is first checked on: most fail there
# share of samples that may land on an opposite-facing face: walls thinner than the tolerance and edges put
# a few there under a true symmetry, a thin shell turned over puts many there
FLIPPED_MAX = 0.1


@dataclass
class Symmetries:
    """What :func:`find_symmetries` found, in BOP's form, with the largest deviation of each."""

    continuous: list[dict]
    discrete: list[np.ndarray]  # (4, 4) each
    seconds: float = 0.0

    def models_info(self) -> dict:
        """The two models_info.json fields."""
        return {
            "symmetries_continuous": [
                {
                    "axis": [round(float(v), 6) for v in c["axis"]],
                    "offset": [round(float(v), 6) for v in c["offset"]],
                }
                for c in self.continuous
            ],
            "symmetries_discrete": [[round(float(v), 8) for v in T.ravel()] for T in self.discrete],
        }


class _Surface:
    """Distances to one mesh and its surface samples."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, n_samples: int, seed: int):
        import trimesh

        mesh = trimesh.Trimesh(vertices, faces, process=False)
        trimesh.repair.fix_normals(mesh)  # consistent winding: scanned meshes mix it, and normals must agree
        vertices, faces = mesh.vertices, mesh.faces
        self.points, self.normals = sample_mesh(mesh, n_samples, seed)  # (S, 3) ×2: outward unit normals
        self.face_normals = np.asarray(mesh.face_normals, np.float64)  # (F, 3)
        self.face_areas = np.asarray(mesh.area_faces, np.float64)  # (F,)
        tri = np.asarray(vertices, np.float64)[np.asarray(faces)]  # (F, 3, 3)
        area = self.face_areas.sum()
        self.centre = (self.face_areas[:, None] * tri.mean(1)).sum(0) / area  # (3,) exact surface centroid
        q = tri - self.centre  # (F, 3, 3)
        qs = q.sum(1)  # (F, 3)
        # ∫ x xᵀ dA over a triangle = A / 12 · (Σ vᵢ vᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ)
        m = np.einsum("fij,fik->fjk", q, q) + np.einsum("fj,fk->fjk", qs, qs)  # (F, 3, 3)
        self.moment = (self.face_areas[:, None, None] / 12.0 * m).sum(0)  # (3, 3)
        self.diameter = diameter_of(np.asarray(vertices, np.float64))
        t = o3d.t.geometry.TriangleMesh()
        t.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
        t.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(t)

    def deviation(self, T: np.ndarray, first: int | None = None) -> tuple[float, float]:
        """For the samples moved by T (4, 4): the largest distance (mm) from the surface, and the share
        that lands on a face turned the other way (a thin shell's inside is not its outside: a bowl turned
        over lies within a wall's thickness of itself). ``first``: only that many samples (they are drawn
        at random, so their largest distance is a lower bound that already rejects most candidates)."""
        points = self.points[:first]
        moved = points @ T[:3, :3].T + T[:3, 3]
        near = self.scene.compute_closest_points(o3d.core.Tensor(moved.astype(np.float32)))
        d = np.linalg.norm(near["points"].numpy() - moved, axis=1)  # (S,)
        faces = near["primitive_ids"].numpy().astype(np.int64)
        facing = np.einsum("ij,ij->i", self.normals[:first] @ T[:3, :3].T, self.face_normals[faces])  # (S,)
        return float(d.max()), float((facing < -0.5).mean())

    def refine(self, T: np.ndarray, steps: int = 6) -> np.ndarray:
        """Point-to-surface ICP of the samples onto the mesh from T: the exact symmetry near a candidate
        whose axis came from sampled or slightly asymmetric geometry."""
        T = T.copy()
        for _ in range(steps):
            moved = self.points @ T[:3, :3].T + T[:3, 3]
            near = self.scene.compute_closest_points(o3d.core.Tensor(moved.astype(np.float32)))
            R, t = kabsch(self.points, near["points"].numpy().astype(np.float64))
            T[:3, :3], T[:3, 3] = R, t
        return T


def _about_centre(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def _candidate_axes(s: _Surface) -> list[np.ndarray]:
    """Principal axes, dominant face normals and their cross products, deduplicated (unit, up to sign)."""
    _, vecs = np.linalg.eigh(s.moment)
    cands: list[np.ndarray] = []
    # dominant normal directions: area per direction, directions merged up to sign within ~5°
    normals = s.face_normals[s.face_areas > 0]
    areas = s.face_areas[s.face_areas > 0]
    order = np.argsort(-areas)
    dominant: list[tuple[np.ndarray, float]] = []
    for i in order[:2000]:
        n = normals[i]
        for k, (d, a) in enumerate(dominant):
            if abs(float(n @ d)) > math.cos(math.radians(5.0)):
                dominant[k] = (d, a + float(areas[i]))
                break
        else:
            dominant.append((n, float(areas[i])))
    dominant.sort(key=lambda da: -da[1])
    top = [d for d, _ in dominant[:6]]
    cands += top  # exact where the mesh has flat faces, so they come first
    cands += [vecs[:, i] for i in range(3)]
    cands += [np.cross(a, b) for i, a in enumerate(top[:3]) for b in top[i + 1 : 3]]
    out: list[np.ndarray] = []
    for c in cands:
        norm = np.linalg.norm(c)
        if norm < 1e-6:
            continue
        c = c / norm
        if all(abs(float(c @ o)) < math.cos(math.radians(2.0)) for o in out):
            out.append(c)
    return out


def _angle(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _axis(R: np.ndarray) -> np.ndarray:
    """Unit rotation axis of R (the eigenvector of eigenvalue 1, also at 180°)."""
    vals, vecs = np.linalg.eig(R)
    w = np.real(vecs[:, np.argmin(np.abs(vals - 1.0))])
    return w / np.linalg.norm(w)


def _closure(gens: list[np.ndarray], ok, limit: int = 64) -> list[np.ndarray]:
    """The group the generators (4, 4) make, identity excluded, each new element verified by ``ok``."""
    group = [np.eye(4)]
    frontier = list(gens)
    while frontier and len(group) < limit:
        T = frontier.pop()
        if any(float(np.abs(T[:3, :3] - G[:3, :3]).max()) < 0.05 for G in group):  # ~3°: refined copies
            continue
        if not ok(T):
            continue
        group.append(T)
        frontier += [T @ G for G in group] + [G @ T for G in group]
    return group[1:]


def models_info_with_symmetries(
    models: Sequence,
    tolerance: float = TOLERANCE,
    n_samples: int = 3000,
    on_model: Callable[[int, Symmetries], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> dict[str, dict]:
    """A models_info.json (obj_id → entry) whose symmetry fields are what :func:`find_symmetries` finds.

    models: objects with ``obj_id``, ``vertices`` (V, 3) mm, ``faces`` and ``info`` (their models_info entry,
    kept but for its symmetries), e.g. :func:`posereg.synth.writer.load_models`'s. ``on_model(obj_id, found)``
    is called after each model (progress, a table), ``on_start(obj_id, n_faces)`` before it."""
    info: dict[str, dict] = {}
    for m in models:
        if on_start is not None:
            on_start(m.obj_id, len(m.faces))
        found = find_symmetries(m.vertices, m.faces, tolerance, n_samples)
        entry = {k: v for k, v in m.info.items() if not k.startswith("symmetries_")}
        info[str(m.obj_id)] = {**entry, **found.models_info()}
        if on_model is not None:
            on_model(m.obj_id, found)
    return info


def find_symmetries(
    vertices: np.ndarray,
    faces: np.ndarray,
    tolerance: float = TOLERANCE,
    n_samples: int = 3000,
    seed: int = 0,
) -> Symmetries:
    """Symmetries of a mesh (vertices (V, 3) mm, faces (F, 3)) within ``tolerance`` × its diameter."""
    import time

    t0 = time.perf_counter()
    s = _Surface(vertices, faces, n_samples, seed)
    tol = tolerance * s.diameter

    def ok(T: np.ndarray) -> bool:
        if s.deviation(T, _PROBE)[0] > tol:  # the same verdict as all samples', at a tenth of the cost
            return False
        dist, flipped = s.deviation(T)
        return dist <= tol and flipped <= FLIPPED_MAX

    def fit(R: np.ndarray) -> np.ndarray | None:
        """The symmetry near rotation R about the centroid (refined when nearly one), or None."""
        T = _about_centre(R, s.centre)
        if s.deviation(T, _PROBE)[0] > 5.0 * tol:
            return None
        dist, flipped = s.deviation(T)
        if dist <= tol and flipped <= FLIPPED_MAX:
            return T
        if dist > 5.0 * tol:
            return None
        T = s.refine(T)
        return T if ok(T) and abs(_angle(T[:3, :3]) - _angle(R)) < 5.0 else None

    continuous: list[dict] = []
    gens: list[np.ndarray] = []
    for axis in _candidate_axes(s):
        if any(abs(float(axis @ c["axis"])) > math.cos(math.radians(2.0)) for c in continuous):
            continue
        T = fit(axis_angle(axis, math.radians(_CONTINUOUS_ANGLES[1])))
        if T is not None:
            a = _axis(T[:3, :3])
            offset = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)[0]
            offset = offset - a * float(a @ (offset - s.centre))  # the axis point nearest the centroid
            turns = [axis_angle(a, math.radians(x)) for x in _CONTINUOUS_ANGLES]
            if all(ok(_about_centre(R, offset)) for R in turns):
                continuous.append({"axis": a, "offset": offset})
                continue
        for n in range(_MAX_FOLD, 1, -1):  # the highest order first: its powers give the lower ones
            T = fit(axis_angle(axis, 2.0 * math.pi / n))
            if T is not None:
                gens.append(T)
                break
    continuous = continuous[:1]  # two continuous axes: a sphere-like surface; BOP annotates one

    def covered(T: np.ndarray) -> bool:  # a turn about the continuous axis: the continuous symmetry has it
        axis = continuous[0]["axis"] if continuous else None
        return axis is not None and abs(float(_axis(T[:3, :3]) @ axis)) > math.cos(math.radians(5.0))

    if continuous:
        a = continuous[0]["axis"]
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        flip = fit(axis_angle(perp / np.linalg.norm(perp), math.pi))
        gens = [T for T in gens if not covered(T)] + ([flip] if flip is not None else [])
    discrete = [T for T in _closure(gens, ok) if not covered(T)]
    if continuous:  # one flip stands for the rest: the continuous turns compose it into every other
        discrete = discrete[:1]
    return Symmetries(continuous, discrete, time.perf_counter() - t0)
