"""Synthetic colour: painted models in coloured PLY, a lit RGB that shows them, geometry left untouched."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from posereg._open3d import o3d
from posereg.bop.images import read_depth, read_mask
from posereg.bop.models import write_model_ply
from posereg.geometry.colour import SurfaceColour
from posereg.geometry.render import MeshHits
from posereg.geometry.surface import SurfaceDistance
from posereg.geometry.transforms import axis_angle
from posereg.synth import generate_dataset
from posereg.synth.lighting import GAMMA, Lighting, shade
from posereg.synth.objects import SYMMETRIC_KINDS, make_object
from posereg.synth.paint import paint_mesh, refine
from posereg.synth.writer import LM_K

SMALL = dict(scenes=1, images_per_scene=2, seed=4, splits=("test",), n_objects=3, symmetric_objects=2)


@pytest.fixture(scope="module")
def coloured(tmp_path_factory):
    """The default (colour, noisy depth) dataset with 3 procedural and 2 shape-symmetric objects."""
    out = tmp_path_factory.mktemp("colour") / "ds"
    generate_dataset(out, **SMALL)
    return out


@pytest.fixture(scope="module")
def colourless(tmp_path_factory):
    out = tmp_path_factory.mktemp("colourless") / "ds"
    generate_dataset(out, colour=False, **SMALL)
    return out


def _files(root: Path, pattern: str) -> list[Path]:
    files = sorted(p.relative_to(root) for p in root.glob(pattern))
    assert files, f"no {pattern} in {root}"
    return files


def _model_colours(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Face centroids (F, 3) mm of a model file and the file's colour there (F, 3) in [0, 1], read by
    trimesh alone: the mean of the corners' vertex colours (a texture sampled at the corners)."""
    mesh = trimesh.load(path, process=False, force="mesh")
    vis = mesh.visual.to_color() if mesh.visual.kind == "texture" else mesh.visual
    corners = np.asarray(vis.vertex_colors)[:, :3][mesh.faces] / 255.0  # (F, 3, 3)
    return np.asarray(mesh.vertices)[mesh.faces].mean(1), corners.mean(1)


def _visible_colours(root: Path, obj_ids=None, min_visib: float = 0.3, models_root: Path | None = None):
    """(model sRGB, image sRGB) pairs, each (N, 3) in [0, 1], of model face centroids seen in the test
    images: a centroid counts when it projects inside its instance's mask_visib (eroded by 3 px against the
    annotation shift) where the measured depth is within 5 mm of its own. models_root: whose models/."""
    models, pairs = {}, []
    models_root = models_root or root
    scene = root / "test" / "000000"
    gts = json.loads((scene / "scene_gt.json").read_text())
    infos = json.loads((scene / "scene_gt_info.json").read_text())
    for im, insts in gts.items():
        rgb = cv2.imread(str(scene / "rgb" / f"{int(im):06d}.png"))[..., ::-1] / 255.0  # (H, W, 3)
        depth = read_depth(scene / "depth" / f"{int(im):06d}.png")  # (H, W) mm
        for g, (gt, info) in enumerate(zip(insts, infos[im], strict=True)):
            if info["visib_fract"] < min_visib or (obj_ids is not None and gt["obj_id"] not in obj_ids):
                continue
            if gt["obj_id"] not in models:
                models[gt["obj_id"]] = _model_colours(models_root / "models" / f"obj_{gt['obj_id']:06d}.ply")
            points, colours = models[gt["obj_id"]]
            mask = read_mask(scene / "mask_visib" / f"{int(im):06d}_{g:06d}.png")
            mask = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            R, t = np.reshape(gt["cam_R_m2c"], (3, 3)), np.asarray(gt["cam_t_m2c"])
            Vc = points @ R.T + t  # (F, 3)
            uv = np.round(Vc[:, :2] / Vc[:, 2:3] * np.diag(LM_K)[:2] + LM_K[:2, 2]).astype(int)  # (V, 2)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
            u, v = uv[ok, 0], uv[ok, 1]
            seen = mask[v, u] & (np.abs(depth[v, u] - Vc[ok, 2]) < 5.0)
            pairs.append((colours[ok][seen], rgb[v[seen], u[seen]]))
    assert pairs, "no visible instance"
    return np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])


def _chroma_correlation(model: np.ndarray, image: np.ndarray) -> list[float]:
    """Per-channel correlation of linear-light chromaticity (r, g, b) / (r + g + b) between model and image
    colours (N, 3): shading and exposure scale a pixel's channels alike, so they drop out; white balance
    (±15 % per channel) barely moves it. Dark and clipped pixels are left out."""
    lm, li = model**GAMMA, image**GAMMA  # (N, 3) linear
    keep = (lm.sum(1) > 0.05) & (li.sum(1) > 0.05) & (image.max(1) < 0.97)
    assert keep.sum() > 200, keep.sum()
    cm = lm[keep] / lm[keep].sum(1, keepdims=True)
    ci = li[keep] / li[keep].sum(1, keepdims=True)
    return [float(np.corrcoef(cm[:, c], ci[:, c])[0, 1]) for c in range(3)]


def test_coloured_ply_round_trips_through_trimesh(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    colours = np.random.default_rng(0).integers(0, 256, size=(len(V), 3)).astype(np.uint8)
    write_model_ply(tmp_path / "c.ply", V, F, colours)
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face" in header  # no alpha
    back = trimesh.load(tmp_path / "c.ply", process=False, force="mesh")
    np.testing.assert_array_equal(back.visual.vertex_colors[:, :3], colours)
    np.testing.assert_allclose(back.vertices, V, atol=1e-4)
    np.testing.assert_array_equal(back.faces, F)
    # without colours: exactly what it wrote before colours existed (trimesh's plain export)
    write_model_ply(tmp_path / "p.ply", V, F)
    assert (tmp_path / "p.ply").read_bytes() == trimesh.Trimesh(V, F, process=False).export(file_type="ply")
    assert trimesh.load(tmp_path / "p.ply", process=False, force="mesh").visual.kind is None
    with pytest.raises(ValueError, match="uint8"):
        write_model_ply(tmp_path / "x.ply", V, F, colours.astype(np.float32))


def test_refine_keeps_the_surface_and_the_original_vertices():
    box = trimesh.creation.box(extents=(100.0, 60.0, 8.0))
    V, F = refine(box.vertices, box.faces, 5.0)
    fine = trimesh.Trimesh(V, F, process=False)
    np.testing.assert_array_equal(V[: len(box.vertices)], box.vertices)
    assert fine.is_watertight and fine.is_winding_consistent
    assert fine.area == pytest.approx(box.area, rel=1e-12)
    assert fine.volume == pytest.approx(box.volume, rel=1e-9)
    np.testing.assert_allclose(fine.face_normals @ [0, 0, 1] > 0.99, np.isclose(V[F].mean(1)[:, 2], 4.0))
    edges = np.linalg.norm(V[fine.edges_unique[:, 0]] - V[fine.edges_unique[:, 1]], axis=1)
    assert edges.max() <= 5.0
    regular = box.area / (5.0**2 / 4) / 2  # vertices of a grid of right triangles with 5 mm hypotenuses
    assert len(V) < 2 * regular  # (red-green refinement of the thin sides made 3× more)


def _bary(uv: np.ndarray) -> np.ndarray:
    return np.column_stack([1.0 - uv.sum(1), uv])  # (N, 3) weights of a, b, c


def test_mesh_hits_interpolate_at_the_point_each_ray_sees():
    mesh = make_object("jug", 150.0, np.random.default_rng(0))
    V, F = refine(mesh.vertices, mesh.faces, 6.0)
    rng = np.random.default_rng(1)
    origins = rng.normal(size=(500, 3)) * 400.0  # (N, 3) mm, around the object
    dirs = rng.normal(size=(500, 3)) * 40.0 - origins  # (N, 3) towards its middle
    prim, uv = MeshHits(V, F).hit(origins, dirs, np.zeros((500, 3)))
    positions = SurfaceColour(corners=V[F])  # (F, 3, 3): positions as the "colour" to interpolate
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    t = scene.cast_rays(o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32)))["t_hit"].numpy()
    hit = np.isfinite(t)
    assert 100 < hit.sum() < 500
    seen = origins[hit] + t[hit, None] * dirs[hit]  # (P, 3)
    np.testing.assert_allclose(positions.at(prim[hit], _bary(uv[hit])), seen, atol=0.01)
    # a ray that misses takes the triangle nearest its given point
    far = np.array([[1e4, 1e4, 1e4]])
    p, q = MeshHits(V, F).hit(far, far, V[F[7]].mean(0, keepdims=True))
    np.testing.assert_allclose(positions.at(p, _bary(q)), V[F[7]].mean(0, keepdims=True), atol=1e-3)


@pytest.mark.parametrize("kind", SYMMETRIC_KINDS)
def test_symmetric_kinds_are_told_apart_only_by_colour(kind):
    mesh = make_object(kind, 180.0, np.random.default_rng(2))  # built along the model axes, the can along z
    if kind == "box":
        syms = [axis_angle(a, np.pi) for a in np.eye(3)]
    else:
        syms = [axis_angle([0.0, 0, 1], a) for a in (np.pi / 2, np.pi)] + [axis_angle([1.0, 0, 0], np.pi)]
    painted = paint_mesh(mesh.vertices, mesh.faces, np.random.default_rng(5), logos=(3, 5))
    assert len(painted.vertices) <= 20000
    X, c = painted.vertices, painted.colours.astype(float)  # (V, 3) each
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(X.astype(np.float32)), o3d.core.Tensor(painted.faces.astype(np.uint32))
    )
    vertices = SurfaceDistance(X)
    for S in syms:
        moved = X @ S.T  # (V, 3)
        off = scene.compute_distance(o3d.core.Tensor(moved.astype(np.float32))).numpy()
        assert off.max() < 0.5  # the shape maps onto itself ...
        differ = np.abs(c - c[vertices.nearest(moved)]).max(1) > 40  # (V,) ... its colour does not
        assert differ.mean() > 0.05, f"{kind}: colour is symmetric too ({differ.mean():.3f})"


def test_shade_is_lambert_plus_ambient_through_gain_white_balance_and_gamma():
    light = Lighting(np.array([0.0, 0.0, -1.0]), 0.3, 1.2, np.array([1.1, 1.0, 0.9]), 0.01)
    albedo = np.full((1, 3, 3), 0.6)
    normals = np.array([[[0, 0, -1.0], [0, 0, 1.0], [1.0, 0, 0]]])  # facing the light, either winding, away
    rays = np.tile([0.0, 0.0, 1.0], (1, 3, 1))
    out = shade(albedo, normals, rays, light, None)
    lit = (0.6**GAMMA * 1.2 * light.white_balance) ** (1 / GAMMA)
    dark = (0.6**GAMMA * 0.3 * 1.2 * light.white_balance) ** (1 / GAMMA)  # ambient only
    np.testing.assert_array_equal(out[0], np.round(np.stack([lit, lit, dark]) * 255).astype(np.uint8))
    noisy = shade(albedo, normals, rays, light, np.random.default_rng(0)).astype(float)
    assert 0 < np.abs(noisy - out).mean() < 6


def test_depth_masks_and_gt_are_the_colourless_bytes(coloured, colourless):
    for pattern in ("test/*/depth/*.png", "test/*/mask/*.png", "test/*/mask_visib/*.png"):
        for rel in _files(coloured, pattern):
            read = read_depth if "depth" in pattern else read_mask
            np.testing.assert_array_equal(read(coloured / rel), read(colourless / rel), err_msg=str(rel))
    for rel in _files(coloured, "test/*/*.json") + ["models/models_info.json", "test_targets_bop19.json"]:
        assert json.loads((coloured / rel).read_text()) == json.loads((colourless / rel).read_text()), rel
    for rel in _files(coloured, "test/*/rgb/*.png"):
        rgb = cv2.imread(str(coloured / rel))
        assert rgb.shape == (480, 640, 3)  # the depth image's size, as BOP lays it out
        assert not np.array_equal(rgb, cv2.imread(str(colourless / rel)))
    for rel in _files(coloured, "models/*.ply"):  # the same surface, finer, painted
        c, p = (trimesh.load(r / rel, process=False, force="mesh") for r in (coloured, colourless))
        assert p.visual.kind is None and len(np.unique(c.visual.vertex_colors, axis=0)) > 1
        np.testing.assert_allclose(c.vertices[: len(p.vertices)], p.vertices)
        assert c.area == pytest.approx(p.area, rel=1e-5)


def test_rgb_shows_the_models_vertex_colours(coloured, colourless):
    model, image = _visible_colours(coloured)
    assert min(_chroma_correlation(model, image)) > 0.85
    # the colourless render paints each object in one colour: no relation to the painted models' colours
    model_again, flat = _visible_colours(colourless, models_root=coloured)
    np.testing.assert_array_equal(model_again, model)  # the same pixels: the geometry is the same
    assert max(_chroma_correlation(model, flat)) < 0.6


def test_symmetric_objects_join_without_symmetries(coloured):
    info = json.loads((coloured / "models" / "models_info.json").read_text())
    assert sorted(map(int, info)) == [1, 2, 3, 4, 5]
    assert not any("symmetries_discrete" in e or "symmetries_continuous" in e for e in info.values())
    box = trimesh.load(coloured / "models" / "obj_000004.ply", process=False, force="mesh")
    assert len(box.vertices) <= 20000 and len(np.unique(box.visual.vertex_colors, axis=0)) > 3


def test_same_seed_same_colours(coloured, tmp_path):
    again = tmp_path / "again"
    generate_dataset(again, **{**SMALL, "images_per_scene": 1})  # image 0 draws alike alone
    for rel in _files(again, "models/*.ply") + _files(again, "test/*/rgb/*.png"):
        assert (again / rel).read_bytes() == (coloured / rel).read_bytes(), rel
    other = tmp_path / "other"
    generate_dataset(other, **{**SMALL, "images_per_scene": 1, "seed": 5})
    first = "models/obj_000001.ply"
    assert (other / first).read_bytes() != (coloured / first).read_bytes()


def test_a_models_folder_renders_its_own_vertex_colours(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    rng = np.random.default_rng(1)
    for obj_id, kind in ((1, "jug"), (2, "camera"), (3, "box")):
        mesh = make_object(kind, 160.0, rng)
        painted = paint_mesh(mesh.vertices, mesh.faces, rng, max_vertices=8000)
        path = models / f"obj_{obj_id:06d}.ply"
        write_model_ply(path, painted.vertices, painted.faces, painted.colours)
    mesh = make_object("hammer", 160.0, rng)
    write_model_ply(models / "obj_000004.ply", mesh.vertices, mesh.faces)  # no colour: a flat albedo
    _write_textured_box(models / "obj_000005.ply")
    out = tmp_path / "ds"
    generate_dataset(out, models_dir=models, scenes=1, images_per_scene=3, seed=2, splits=("test",))
    assert (out / "models" / "obj_000001.ply").read_bytes() == (models / "obj_000001.ply").read_bytes()
    model, image = _visible_colours(out, obj_ids={1, 2, 3}, min_visib=0.2)
    assert min(_chroma_correlation(model, image)) > 0.85
    model, image = _visible_colours(out, obj_ids={5}, min_visib=0.2)  # the texture's six colours
    assert min(_chroma_correlation(model, image)) > 0.85


def _write_textured_box(path: Path) -> None:
    """A box whose six sides show six texels of a PNG beside it (PLY ``s t`` + ``comment TextureFile``);
    finely meshed and unmerged, so every face has its own UVs."""
    box = trimesh.creation.box(extents=(120.0, 80.0, 50.0))
    V, F = refine(box.vertices, box.faces, 8.0)
    V, F = V[F].reshape(-1, 3), np.arange(3 * len(F)).reshape(-1, 3)  # (3F, 3): unmerged
    mesh = trimesh.Trimesh(V, F, process=False)
    n = mesh.face_normals  # (F, 3)
    side = np.argmax(np.abs(n), 1) * 2 + (n.max(1) > 0.5)  # (F,) 0..5
    uv = np.column_stack([np.repeat((side + 0.5) / 6.0, 3), np.full(len(V), 0.5)])  # (3F, 2) texel centres
    texels = np.array(
        [[[230, 40, 40], [40, 200, 60], [50, 60, 220], [230, 220, 50], [40, 210, 210], [200, 50, 200]]]
    )
    cv2.imwrite(str(path.with_name("texture.png")), texels[..., ::-1].astype(np.uint8))
    from PIL import Image

    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texels.astype(np.uint8)))
    data = mesh.export(file_type="ply")
    path.write_bytes(
        data.replace(b"comment https://github.com/mikedh/trimesh", b"comment TextureFile texture.png", 1)
    )


def test_refine_to_budget_is_kept_by_content_and_hands_out_copies():
    from posereg.synth.paint import refine_to_budget

    mesh = make_object("box", 120.0, np.random.default_rng(3))
    V1, F1 = refine_to_budget(mesh.vertices, mesh.faces, max_vertices=3000)
    V1 += 1.0  # a caller's edit must not reach the kept copy
    V2, F2 = refine_to_budget(mesh.vertices, mesh.faces, max_vertices=3000)
    np.testing.assert_array_equal(V2 + 1.0, V1)
    np.testing.assert_array_equal(F1, F2)
    V3, _ = refine_to_budget(mesh.vertices, mesh.faces, max_vertices=1000)  # another budget: its own entry
    assert len(V3) < len(V2)
