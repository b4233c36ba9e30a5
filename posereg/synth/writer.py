"""Write a complete synthetic BOP dataset: models, train/test splits, GT, GT info and test targets.

Every image is an independent tabletop (docs/SYNTH.md, "Scenes"): 3–5 objects in random rotations resting on
a plane, 1–3 occluding distractors, a random elevated camera; depth ray-cast on the CPU
(:class:`~posereg.geometry.render.DepthRenderer`), then the sensor model of :mod:`posereg.synth.noise`.
``mask/`` is each GT pose's exact silhouette, ``mask_visib/`` its visible part with the sensor model's
border misalignment; ``scene_gt_info.json`` counts describe the exact masks. Each image draws from its own
generator seeded by (seed, split, scene, image), so results do not depend on the order of generation.
RGB (docs/SYNTH.md, "Colour"): every surface carries colour — the models' vertex colours (procedural objects
painted by :mod:`posereg.synth.paint`), patterned distractors and table — lit and exposed by
:mod:`posereg.synth.lighting`; colour draws come from generators of their own, so depth, masks and GT are
the same bytes with or without it.
World frame: z up, the plane's top at z = 0. Camera frame: OpenCV (x right, y down, z forward). Units mm.
"""

from __future__ import annotations

import os
import shutil
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from posereg import outputs
from posereg.bop import io
from posereg.errors import PoseregError, input_error
from posereg.fsutil import atomic_write, write_json
from posereg.geometry.colour import SurfaceColour
from posereg.geometry.render import DepthRenderer, MeshHits
from posereg.geometry.transforms import axis_angle, diameter_of, random_rotation
from posereg.synth.lighting import sample_lighting, shade
from posereg.synth.noise import SensorNoise, apply_sensor_noise, incidence_angle, misalign_mask
from posereg.synth.objects import procedural_objects, symmetric_objects
from posereg.synth.paint import ColourMesh, paint_mesh, table_texture

__all__ = [
    "LM_K",
    "IMAGE_SIZE",
    "Model",
    "generate_dataset",
    "load_models",
    "make_models",
    "model_colour",
    "scene_rgb",
]

LM_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])  # LM / LM-O camera
IMAGE_SIZE = (640, 480)  # width, height
DEPTH_SCALE = 1.0  # depth PNG value × DEPTH_SCALE = mm
_PLANE_SIZE = (4000.0, 4000.0, 20.0)


@dataclass
class Model:
    """An object model as the generator uses it: a mesh in mm and its models_info entry."""

    obj_id: int
    vertices: np.ndarray  # (V, 3) mm
    faces: np.ndarray  # (F, 3)
    info: dict  # models_info entry (diameter, min_*, size_*, optional symmetries)
    colour: SurfaceColour | None = None  # a loaded model's own colour (vertex colours, a texture), if any
    painted: ColourMesh | None = None  # a procedural model's painted, finer copy (what its PLY holds)


@dataclass
class _Placed:
    """A mesh placed in the world: model→world rotation and translation (mm)."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)


def _models_info_entry(vertices: np.ndarray) -> dict:
    lo, hi = vertices.min(0), vertices.max(0)
    e = {"diameter": round(diameter_of(vertices), 6)}
    for i, a in enumerate("xyz"):
        e[f"min_{a}"] = round(float(lo[i]), 6)
    for i, a in enumerate("xyz"):
        e[f"size_{a}"] = round(float(hi[i] - lo[i]), 6)
    return e


def make_models(n: int, rng: np.random.Generator, symmetric: bool = False, first_id: int = 1) -> list[Model]:
    """``n`` procedural asymmetric objects (ids first_id…) with their models_info entries; ``symmetric``:
    shape-symmetric boxes and cans instead (:func:`~posereg.synth.objects.symmetric_objects`)."""
    out = []
    for i, (_, mesh) in enumerate((symmetric_objects if symmetric else procedural_objects)(n, rng)):
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        out.append(Model(first_id + i, V, F, _models_info_entry(V)))
    return out


def _model_files(d: Path) -> dict[int, Path]:
    files = {}
    for p in sorted(d.glob("obj_*.ply")):
        try:
            files[int(p.stem[4:])] = p
        except ValueError:
            continue
    return files


def load_models(models_dir: str | Path) -> list[Model]:
    """Models of a BOP ``models/`` folder with their models_info entries (computed if absent) and their
    colour (:func:`posereg.bop.io.read_model`: vertex colours or a texture; None where a file has neither)."""
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise input_error(models_dir, "models folder not found")
    files = _model_files(models_dir)
    if not files:
        raise input_error(models_dir, "no obj_NNNNNN.ply models in this folder")
    info_path = models_dir / "models_info.json"
    raw = io.load_json(info_path) if info_path.is_file() else None
    parsed = io.read_models_info(info_path) if raw is not None else {}
    models = []
    for obj_id, p in files.items():
        m = io.read_model(p, obj_id, parsed.get(obj_id))
        info = raw.get(str(obj_id)) if raw is not None else None
        models.append(Model(obj_id, m.vertices, m.faces, info or _models_info_entry(m.vertices), m.colour))
    return models


# --- scene sampling -----------------------------------------------------------------------------------
def _look_at(center: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World→camera (R, t) of an OpenCV camera at ``center`` looking at ``target`` (world z up)."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    R = axis_angle([0, 0, 1], roll) @ R
    return R, -R @ center


def _distractor(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A box or cylinder standing on z = 0: vertices, faces, footprint radius, height (mm)."""
    h = rng.uniform(60, 220)
    if rng.random() < 0.5:
        sx, sy = rng.uniform(30, 120, size=2)
        m = trimesh.creation.box(extents=(sx, sy, h))
        r = 0.5 * np.hypot(sx, sy)
    else:
        r = rng.uniform(20, 60)
        m = trimesh.creation.cylinder(radius=r, height=h, sections=32)
    m.apply_translation([0, 0, h / 2])
    return np.asarray(m.vertices), np.asarray(m.faces), float(r), float(h)


def stable_rotations(model: Model, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """The model's resting orientations on a plane: rotations (P, 3, 3) that put a facet of its convex hull
    (Open3D) face down, for the ``n`` largest facets whose polygon holds the surface centroid's projection
    (quasi-static stability), with probabilities (P,) in proportion to facet area."""
    from posereg._open3d import o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(model.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(model.faces, np.int32)),
    )
    hull, _ = mesh.compute_convex_hull()
    hull.compute_triangle_normals()
    V, F = np.asarray(hull.vertices), np.asarray(hull.triangles)  # (V, 3), (F, 3)
    normals = np.asarray(hull.triangle_normals)  # (F, 3) outward
    tri = V[F]  # (F, 3, 3)
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)  # (F,)
    com = np.asarray(model.vertices, np.float64).mean(0)
    facets: list[tuple[np.ndarray, float, np.ndarray]] = []  # (normal, area, vertex indices)
    for f in np.argsort(-areas):
        for k, (nrm, area, idx) in enumerate(facets):
            if float(normals[f] @ nrm) > np.cos(np.radians(2.0)):
                facets[k] = (nrm, area + float(areas[f]), np.union1d(idx, F[f]))
                break
        else:
            facets.append((normals[f], float(areas[f]), F[f].copy()))
    out, weights = [], []
    for nrm, area, idx in sorted(facets, key=lambda x: -x[1]):
        R = _turn_onto(nrm, np.array([0.0, 0.0, -1.0]))  # the facet faces down
        pts = (V[idx] - com) @ R.T  # (k, 3): the facet at z = const below the centroid
        if _inside_convex(pts[:, :2], np.zeros(2)):
            out.append(R)
            weights.append(area)
        if len(out) == n:
            break
    if not out:
        return np.eye(3)[None], np.ones(1)
    w = np.asarray(weights)
    return np.stack(out), w / w.sum()


def _turn_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return axis_angle(perp / np.linalg.norm(perp), np.pi)
    return axis_angle(axis / s, float(np.arctan2(s, c)))


def _inside_convex(pts: np.ndarray, p: np.ndarray) -> bool:
    """Whether 2-D point p lies inside the convex hull of pts (k, 2) (angular sort, then edge signs)."""
    c = pts.mean(0)
    order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))
    q = pts[order]
    e = np.roll(q, -1, axis=0) - q  # (k, 2) edges, counter-clockwise
    r = p - q
    return bool(np.all(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0] >= -1e-6))


def sample_scene(
    models: Sequence[Model],
    rng: np.random.Generator,
    all_models: bool = False,
    stable: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
    occluders: tuple[int, int] = (1, 3),
    elevation_deg: tuple[float, float] = (30.0, 80.0),
):
    """One tabletop: (object indices, objects, distractors, plane, camera R_w2c, t_w2c).

    all_models: place every model, in the given order (online training pairs), instead of 3–5 at random.
    stable: model index → (rotations, probabilities) of its resting poses (:func:`stable_rotations`): each
    object then rests on one of them, turned about the vertical at random, as objects lie in real scenes,
    instead of a uniformly random rotation. occluders: (min, max) distractors standing in front of objects;
    elevation_deg: the camera's elevation range above the table."""
    if all_models:
        chosen = list(range(len(models)))
    else:
        k = int(min(len(models), rng.integers(3, 6)))
        chosen = [int(i) for i in rng.choice(len(models), size=k, replace=False)]
    dist = rng.uniform(450.0, 1200.0)  # camera to the middle of the layout (LM's test range is 0.6–1.1 m)
    radius = 0.25 * dist  # layout radius: the objects stay in a 640×480 view at that distance

    rots, lifts, radii = [], [], []
    for i in chosen:
        if stable is not None:
            Rs, probs = stable[i]
            R = axis_angle([0.0, 0.0, 1.0], rng.uniform(0.0, 2 * np.pi)) @ Rs[rng.choice(len(Rs), p=probs)]
        else:
            R = random_rotation(rng)
        V = models[i].vertices @ R.T  # (V, 3) rotated, model origin at 0
        rots.append(R)
        lifts.append(-V[:, 2].min() + rng.uniform(0.0, 5.0))  # lowest point 0–5 mm above the plane
        radii.append(float(np.linalg.norm(V[:, :2], axis=1).max()))
    xy: list[np.ndarray] = []
    for r in radii:  # rejection sampling without overlaps of the footprint circles; widen when crowded
        for attempt in range(200):
            rho = radius * (1.0 + attempt / 50.0)
            p = rng.uniform(-rho, rho, size=2)
            if np.linalg.norm(p) <= rho and all(
                np.linalg.norm(p - q) > 0.9 * (r + rq) for q, rq in zip(xy, radii[: len(xy)], strict=True)
            ):
                break
        xy.append(p)
    objects = [
        _Placed(models[i].vertices, models[i].faces, R, np.array([p[0], p[1], z]))
        for i, R, p, z in zip(chosen, rots, xy, lifts, strict=True)
    ]

    middle = np.append(np.mean(xy, axis=0), 40.0)
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*elevation_deg))
    center = middle + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    R_w2c, t_w2c = _look_at(center, middle, np.radians(rng.uniform(-15.0, 15.0)))

    distractors = []
    for _ in range(int(rng.integers(occluders[0], occluders[1] + 1))):  # between an object and the camera
        V, F, rd, _h = _distractor(rng)
        j = int(rng.integers(len(objects)))
        to_cam = center[:2] - xy[j]
        to_cam /= max(np.linalg.norm(to_cam), 1e-9)
        side = np.array([-to_cam[1], to_cam[0]])
        p = xy[j] + to_cam * (radii[j] + rd + rng.uniform(20, 120)) + side * rng.uniform(-0.5, 0.5) * radii[j]
        distractors.append(_Placed(V, F, axis_angle([0, 0, 1], rng.uniform(0, np.pi)), np.append(p, 0.0)))

    plane_mesh = trimesh.creation.box(extents=_PLANE_SIZE)
    plane = _Placed(
        np.asarray(plane_mesh.vertices),
        np.asarray(plane_mesh.faces),
        np.eye(3),
        np.array([middle[0], middle[1], -_PLANE_SIZE[2] / 2]),
    )
    return chosen, objects, distractors, plane, R_w2c, t_w2c


# --- one image --------------------------------------------------------------------------------------
def _bbox(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of a bool mask; [-1, -1, -1, -1] when empty (BOP convention)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _bbox_projected(V_cam: np.ndarray, K: np.ndarray) -> list[int]:
    """[x, y, w, h] of the pixels the projected vertices fall in (may extend past the image)."""
    uv = V_cam[:, :2] / V_cam[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]  # (V, 2); pixel j covers [j−½, j+½)
    lo, hi = np.floor(uv.min(0) + 0.5).astype(int), np.floor(uv.max(0) + 0.5).astype(int)
    return [int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)]


def _silhouette(
    renderer: DepthRenderer, mesh: tuple[np.ndarray, np.ndarray], R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, list[int]]:
    """Exact silhouette (H, W) bool of one mesh alone, and its bbox_obj [x, y, w, h].

    Rays are cast only inside the projected bounding box, past the image borders too, so that bbox_obj
    of a truncated object extends beyond the image as in BOP. The crop's camera has its principal point
    shifted by the crop origin: every ray is the full image's ray through the same pixel.
    """
    K, W, H = renderer.K, renderer.width, renderer.height
    V = mesh[0] @ R.T + t  # (V, 3) camera frame
    if V[:, 2].min() <= 1.0:  # reaches behind the camera: the projected box is meaningless
        sil = renderer.render([mesh], [(R, t)])[0] > 0
        return sil, _bbox(sil)
    x, y, w, h = _bbox_projected(V, K)
    x, y = max(x, -2 * W), max(y, -2 * H)  # a bounded canvas: 5× the image at most
    w, h = min(w, 3 * W - x), min(h, 3 * H - y)
    Kc = K.copy()
    Kc[0, 2] -= x
    Kc[1, 2] -= y
    crop = DepthRenderer(Kc, w, h).render([mesh], [(R, t)])[0] > 0  # (h, w)
    bx, by, bw, bh = _bbox(crop)
    bbox_obj = [bx + x, by + y, bw, bh] if bw > 0 else [-1, -1, -1, -1]
    sil = np.zeros((H, W), bool)
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    if x1 > x0 and y1 > y0:
        sil[y0:y1, x0:x1] = crop[y0 - y : y1 - y, x0 - x : x1 - x]
    return sil, bbox_obj


def _shade(label: np.ndarray, normals: np.ndarray, K: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """A Lambertian head-light render for overlays: (H, W, 3) uint8 RGB; albedo (L, 3) per label."""
    cos = np.cos(incidence_angle(normals, K))  # (H, W)
    base = albedo[np.clip(label, 0, None)]  # (H, W, 3)
    img = base * (0.25 + 0.75 * cos)[..., None]
    img[label < 0] = 0.0
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


@dataclass
class _Colour:
    """What the RGB render knows of the models: their coloured surfaces and ray-casting scenes."""

    surfaces: list[SurfaceColour]  # per model: its albedo on the faces of ...
    hits: list[MeshHits]  # ... this mesh in the model frame (the painted copy, or the model itself)

    @staticmethod
    def of(models: Sequence[Model], colours: np.ndarray) -> _Colour:
        """Each model's :func:`model_colour`, with ``colours[k]`` (O, 3) as the flat albedo of the k-th."""
        pairs = [model_colour(m, flat) for m, flat in zip(models, colours, strict=True)]
        return _Colour([p[0] for p in pairs], [p[1] for p in pairs])


def model_colour(model: Model, flat: np.ndarray) -> tuple[SurfaceColour, MeshHits]:
    """A model's albedo and the mesh it lies on: its painted copy first, then its own colour, else the flat
    albedo ``flat`` (3,) in [0, 1] on its faces."""
    if model.painted is not None:
        return model.painted.surface(), MeshHits(model.painted.vertices, model.painted.faces)
    F = np.asarray(model.faces)
    own = (
        model.colour
        if model.colour is not None
        else SurfaceColour(corners=np.broadcast_to(flat, (len(F), 3, 3)))
    )
    return own, MeshHits(model.vertices, F)


def scene_rgb(
    renderer: DepthRenderer,
    cast: tuple[np.ndarray, np.ndarray, np.ndarray],
    placed: Sequence[_Placed],
    poses: Sequence[tuple[np.ndarray, np.ndarray]],
    objects: Sequence[tuple[SurfaceColour, MeshHits]],
    base: np.ndarray,
    camera: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
) -> np.ndarray:
    """The RGB image (H, W, 3) uint8 of a :func:`sample_scene` tabletop: ``objects`` (each object's
    :func:`model_colour`), then its distractors painted from ``rng`` on their base albedo ``base`` (D, 3),
    the table last (:func:`_colour_image` says the rest)."""
    distractors = placed[len(objects) : len(placed) - 1]
    painted = [  # coarser than the models: distractors are plain cartons and tins
        paint_mesh(d.vertices, d.faces, rng, 2000, b, edge_rel=1 / 30)
        for d, b in zip(distractors, base, strict=True)
    ]
    return _colour_image(
        renderer,
        cast,
        placed,
        poses,
        [o[0] for o in objects] + [c.surface() for c in painted],
        [o[1] for o in objects] + [MeshHits(c.vertices, c.faces) for c in painted],
        camera,
        rng,
    )


def _colour_image(
    renderer: DepthRenderer,
    cast: tuple[np.ndarray, np.ndarray, np.ndarray],
    placed: Sequence[_Placed],
    poses: Sequence[tuple[np.ndarray, np.ndarray]],
    surfaces: Sequence[SurfaceColour],
    hits: Sequence[MeshHits],
    camera: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
) -> np.ndarray:
    """The RGB image (H, W, 3) uint8 of one scene (:mod:`posereg.synth.lighting`).

    cast: depth, label, normals of the scene's ray cast; placed/poses: its meshes (objects, distractors,
    the plane last) and model→camera poses; surfaces/hits: the colour of each but the plane and the mesh it
    lies on. Each pixel's albedo is its surface's colour at the point the pixel sees (ray-cast on that
    mesh alone: vertex colours interpolated, or the texture), the table's a texture of world xy.
    """
    depth, label, normals = cast  # (H, W), (H, W), (H, W, 3)
    rays = renderer.rays  # (H, W, 3)
    H, W = label.shape
    albedo = np.full((H * W, 3), rng.uniform(0.2, 0.5), np.float32)  # background: a grey wall
    flat_rays, flat_depth = rays.reshape(-1, 3), depth.ravel()  # (H·W, 3), (H·W,)
    order = np.argsort(label.ravel(), kind="stable")  # (H·W,) pixels grouped by what they see
    ends = np.searchsorted(label.ravel()[order], np.arange(-1, len(placed)), side="right")  # (L + 1,)
    for g, (sc, look, (R, t)) in enumerate(zip(surfaces, hits, poses[: len(surfaces)], strict=True)):
        px = order[ends[g] : ends[g + 1]]  # (P,) the pixels of mesh g
        if len(px):
            d = flat_rays[px].astype(np.float64) @ R  # (P, 3) ray directions in the model frame
            o = np.broadcast_to(-(R.T @ t), d.shape)  # (P, 3) the camera centre there
            prim, uv = look.hit(o, d, o + flat_depth[px, None] * d)  # (P,), (P, 2)
            albedo[px] = sc.at(prim, np.column_stack([1.0 - uv.sum(1), uv]))
    R_w2c, t_w2c = camera
    px = order[ends[len(placed) - 1] : ends[len(placed)]]  # the table
    world = (flat_rays[px] * flat_depth[px, None] - t_w2c) @ R_w2c  # (P, 3)
    albedo[px] = table_texture(rng)(world[:, :2])
    n = np.where((label >= 0)[..., None], normals, np.float32(0.0))  # (H, W, 3); misses: ambient only
    return shade(albedo.reshape(H, W, 3), n, rays, sample_lighting(rng, R_w2c), rng)


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())


def _render_image(
    scene_dir: Path,
    im_id: int,
    models: Sequence[Model],
    colours: np.ndarray,
    renderer: DepthRenderer,
    noise: SensorNoise | None,
    rng: np.random.Generator,
    stable: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
    occluders: tuple[int, int] = (1, 3),
    colour: tuple[_Colour, np.random.Generator] | None = None,
) -> tuple[list[dict], list[dict], dict]:
    """Render, add noise, write depth/rgb/masks of one image; returns its scene_gt, scene_gt_info, camera.

    colour: the models' colour and this image's colour generator (None: one flat albedo per object, the
    ``colours`` (O, 3)); every other draw comes from ``rng``, in the same order either way."""
    K = renderer.K
    low = occluders != (1, 3)  # a cluttered split is seen from lower down, as a robot's camera sees a shelf
    chosen, objects, distractors, plane, R_w2c, t_w2c = sample_scene(
        models, rng, stable=stable, occluders=occluders, elevation_deg=(15.0, 40.0) if low else (30.0, 80.0)
    )
    placed = objects + distractors + [plane]
    meshes = [(p.vertices, p.faces) for p in placed]
    poses = [(R_w2c @ p.R, R_w2c @ p.t + t_w2c) for p in placed]  # model→camera
    depth, label, normals = renderer.render_normals(meshes, poses)  # (H, W), (H, W), (H, W, 3)

    base = rng.uniform(0.3, 0.9, size=(len(distractors), 3))  # (D, 3) distractor albedo, drawn either way
    if colour is None:
        albedo = np.concatenate([colours[chosen], base, [[0.55, 0.5, 0.45]]])  # (L, 3)
        rgb = _shade(label, normals, K, albedo)
    else:
        col, crng = colour
        rgb = scene_rgb(
            renderer,
            (depth, label, normals),
            placed,
            poses,
            [(col.surfaces[i], col.hits[i]) for i in chosen],
            base,
            (R_w2c, t_w2c),
            crng,
        )
    _write_rgb(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
    measured = depth if noise is None else apply_sensor_noise(depth, normals, K, rng, noise)
    io.write_depth(scene_dir / "depth" / f"{im_id:06d}.png", measured, DEPTH_SCALE)

    gts, infos = [], []
    for g, (i, (R, t)) in enumerate(zip(chosen, poses[: len(objects)], strict=True)):
        silhouette, bbox_obj = _silhouette(renderer, meshes[g], R, t)  # (H, W) exact, unoccluded
        visib = label == g  # (H, W) exact visible part
        shown = (
            visib if noise is None else misalign_mask(visib, rng, noise.mask_shift_px, noise.mask_morph_px)
        )
        io.write_mask(scene_dir / "mask" / f"{im_id:06d}_{g:06d}.png", silhouette)
        io.write_mask(scene_dir / "mask_visib" / f"{im_id:06d}_{g:06d}.png", shown)
        n_all, n_vis = int(silhouette.sum()), int(visib.sum())
        gts.append(
            {
                "cam_R_m2c": [float(v) for v in R.ravel()],
                "cam_t_m2c": [float(v) for v in t],
                "obj_id": int(models[i].obj_id),
            }
        )
        infos.append(
            {
                "bbox_obj": bbox_obj,
                "bbox_visib": _bbox(visib),
                "px_count_all": n_all,
                "px_count_valid": int((silhouette & (measured > 0)).sum()),
                "px_count_visib": n_vis,
                "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
            }
        )
    camera = {
        "cam_K": [float(v) for v in K.ravel()],
        "depth_scale": DEPTH_SCALE,
        "cam_R_w2c": [float(v) for v in R_w2c.ravel()],
        "cam_t_w2c": [float(v) for v in t_w2c],
    }
    return gts, infos, camera


# --- the dataset --------------------------------------------------------------------------------------
def _copy_file(src: Path, dst: Path) -> None:
    with atomic_write(dst, "wb") as f:
        f.write(src.read_bytes())


def _texture_files(ply: Path) -> list[str]:
    """The texture images a PLY names in its header (``comment TextureFile NAME``), relative to it."""
    with open(ply, "rb") as f:
        head = f.read(4096)
    head = head.split(b"end_header")[0].decode("ascii", errors="replace")
    return [
        line.split(None, 2)[2].strip()
        for line in head.splitlines()
        if line.startswith("comment TextureFile ")
    ]


def _write_models(root: Path, models: Sequence[Model], models_dir: Path | None) -> None:
    """models/ and models_eval/: the given BOP files byte for byte, or the procedural meshes (their
    painted, finer copies when they have colour)."""
    for sub in ("models", "models_eval"):
        src_dir = models_dir
        if models_dir is not None and sub == "models_eval" and (models_dir.parent / sub).is_dir():
            src_dir = models_dir.parent / sub  # the dataset's own resampled eval models
        for m in models:
            dst = root / sub / f"obj_{m.obj_id:06d}.ply"
            if src_dir is None and m.painted is not None:
                io.write_model_ply(dst, m.painted.vertices, m.painted.faces, m.painted.colours)
            elif src_dir is None:
                io.write_model_ply(dst, m.vertices, m.faces)
            else:
                src = src_dir / dst.name if (src_dir / dst.name).is_file() else models_dir / dst.name
                _copy_file(src, dst)
                for name in _texture_files(src):  # a textured model's images travel with it
                    if (src.parent / name).is_file() and not (dst.parent / name).exists():
                        _copy_file(src.parent / name, dst.parent / name)
        if src_dir is not None and (src_dir / "models_info.json").is_file():
            _copy_file(src_dir / "models_info.json", root / sub / "models_info.json")
        else:
            write_json(root / sub / "models_info.json", {str(m.obj_id): m.info for m in models})


def _paint_models(models: Sequence[Model], seed: int, n_asymmetric: int) -> None:
    """Paint procedural models (:func:`~posereg.synth.paint.paint_mesh`), each from its own generator; the
    symmetric ones (after the first ``n_asymmetric``) get 3–5 logos, so that colour breaks their symmetry."""
    for k, m in enumerate(models):
        logos = (1, 4) if k < n_asymmetric else (3, 5)
        m.painted = paint_mesh(m.vertices, m.faces, np.random.default_rng([seed, 0xC1, k]), logos=logos)


def _per_split(value: int | Mapping[str, int], split: str, what: str) -> int:
    n = value.get(split, 0) if isinstance(value, Mapping) else value
    if int(n) != n or n < 0:
        raise PoseregError(f"{what} must be a non-negative integer, got {n!r} for split {split}")
    return int(n)


def generate_dataset(
    out: str | Path,
    models_dir: str | Path | None = None,
    scenes: int | Mapping[str, int] = 2,
    images_per_scene: int | Mapping[str, int] = 10,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    splits: Sequence[str] = ("train", "test"),
    n_objects: int = 5,
    noise: SensorNoise | None = SensorNoise(),
    overwrite: bool = False,
    table_top: bool = False,
    visibility: tuple[float, float] | None = None,
    obj_ids: Sequence[int] | None = None,
    colour: bool = True,
    symmetric_objects: int = 0,
) -> dict:
    """Write a synthetic BOP dataset to ``out`` and return a summary.

    ``models_dir``: a BOP models folder instead of ``n_objects`` procedural objects (its models_info.json,
    symmetries included, is copied; a sibling ``models_eval/`` too). ``scenes`` / ``images_per_scene``: one
    number for every split, or ``{split: n}``. ``noise=None``: perfect depth and exact masks. ``progress(done,
    total)`` after every image. ``table_top``: objects rest on their stable poses (:func:`stable_rotations`);
    ``visibility`` (lo, hi): test targets are the instances with lo ≤ visib_fract ≤ hi only (default: BOP's
    ≥ 0.1); ``obj_ids``: only these models of ``models_dir``. ``colour``: painted models and a lit RGB
    (``False``: one flat colour per object, colourless PLY; depth, masks and GT are the same bytes either
    way); ``symmetric_objects``: that many shape-symmetric boxes and cans after the procedural objects,
    told apart only by colour. Built in a hidden sibling folder, moved into place when complete, marked as
    posereg's (``outputs.MARKER``); a non-empty ``out`` is refused unless ``overwrite`` and marked. Summary:
    ``{"out", "objects", "splits": {split: {"scenes", "images", "instances"}}, "targets", "seconds"}``.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise input_error(out, "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise input_error(out, "folder exists and is not empty (choose another or allow overwriting)")
    # never over its own models; overwrite only a dataset posereg made (its marker), never a user's folder
    outputs.check(
        [("models_dir", models_dir)], [outputs.folder("out", out, ("*",), ("*",) if overwrite else ())]
    )
    if not splits:
        raise PoseregError("no splits to generate")
    plan = {
        s: (_per_split(scenes, s, "scenes"), _per_split(images_per_scene, s, "images_per_scene"))
        for s in splits
    }
    total = sum(a * b for a, b in plan.values())
    if total == 0:
        raise PoseregError("nothing to generate: every split has 0 scenes or 0 images")

    if int(symmetric_objects) != symmetric_objects or symmetric_objects < 0:
        raise PoseregError(f"symmetric_objects must be a non-negative integer, got {symmetric_objects!r}")
    if models_dir is not None:
        if symmetric_objects:
            raise PoseregError("symmetric_objects are procedural: they cannot join a models folder")
        models_dir = Path(models_dir)
        models = load_models(models_dir)
        if obj_ids is not None:
            missing = sorted(set(obj_ids) - {m.obj_id for m in models})
            if missing:
                raise input_error(models_dir, f"has no models for obj_id {missing}")
            models = [m for m in models if m.obj_id in set(obj_ids)]
    else:
        if n_objects < 1:
            raise PoseregError(f"n_objects must be at least 1, got {n_objects}")
        models = make_models(n_objects, np.random.default_rng([seed, 0x0B]))
        sym_rng = np.random.default_rng([seed, 0x5B])
        models += make_models(int(symmetric_objects), sym_rng, symmetric=True, first_id=n_objects + 1)
    colours = np.random.default_rng([seed, 0xC0]).uniform(0.35, 1.0, size=(len(models), 3))  # (O, 3) albedo
    if colour and models_dir is None:
        _paint_models(models, seed, n_objects)
    painted = _Colour.of(models, colours) if colour else None
    stable = {i: stable_rotations(m) for i, m in enumerate(models)} if table_top else None
    lo, hi = visibility if visibility is not None else (0.1, 1.0)
    occluders = (2, 5) if visibility is not None else (1, 3)  # a visibility range asks for clutter
    if not 0.0 <= lo < hi <= 1.0:
        raise PoseregError(f"visibility range must satisfy 0 <= lo < hi <= 1, got {lo}, {hi}")

    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    try:
        _write_models(stage, models, models_dir)
        outputs.mark(stage, "synthetic BOP dataset")
        W, H = IMAGE_SIZE
        K = LM_K
        write_json(
            stage / "camera.json",
            {
                "cx": K[0, 2],
                "cy": K[1, 2],
                "depth_scale": DEPTH_SCALE,
                "fx": K[0, 0],
                "fy": K[1, 1],
                "height": H,
                "width": W,
            },
        )
        renderer = DepthRenderer(K, W, H)
        summary_splits: dict[str, dict] = {}
        targets: list[dict] = []
        done = 0
        for split in splits:
            n_scenes, n_images = plan[split]
            n_inst = 0
            tag = zlib.crc32(split.encode())
            for scene_id in range(n_scenes):
                scene_dir = stage / split / f"{scene_id:06d}"
                scene_gt, scene_info, scene_cam = {}, {}, {}
                for im_id in range(n_images):
                    rng = np.random.default_rng([seed, tag, scene_id, im_id])
                    crng = np.random.default_rng([seed, tag, scene_id, im_id, 0xC2])  # colour draws only
                    gts, infos, cam = _render_image(
                        scene_dir,
                        im_id,
                        models,
                        colours,
                        renderer,
                        noise,
                        rng,
                        stable,
                        occluders,
                        None if painted is None else (painted, crng),
                    )
                    scene_gt[str(im_id)], scene_info[str(im_id)], scene_cam[str(im_id)] = gts, infos, cam
                    n_inst += len(gts)
                    if split == "test":
                        targets += [
                            {"im_id": im_id, "inst_count": 1, "obj_id": g["obj_id"], "scene_id": scene_id}
                            for g, info in zip(gts, infos, strict=True)
                            if lo <= info["visib_fract"] <= hi
                        ]
                    done += 1
                    if progress is not None:
                        progress(done, total)
                write_json(scene_dir / "scene_camera.json", scene_cam)
                write_json(scene_dir / "scene_gt.json", scene_gt)
                write_json(scene_dir / "scene_gt_info.json", scene_info)
            summary_splits[split] = {"scenes": n_scenes, "images": n_scenes * n_images, "instances": n_inst}
        if "test" in splits:
            write_json(stage / "test_targets_bop19.json", targets, indent=None)
        _replace_dir(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return {
        "out": str(out),
        "objects": [m.obj_id for m in models],
        "splits": summary_splits,
        "targets": len(targets),
        "seconds": time.perf_counter() - t0,
    }


def _replace_dir(new: Path, out: Path) -> None:
    """Move the finished folder ``new`` to ``out``, replacing an existing ``out`` only at the last moment."""
    if out.is_dir() and any(out.iterdir()):
        trash = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, trash)
        os.replace(new, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        if out.is_dir():
            out.rmdir()
        os.replace(new, out)
