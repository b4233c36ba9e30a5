"""Colour where depth cannot tell: coloured models in, the colour correlation, and the +icp colour term."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from posereg._open3d import o3d
from posereg.bop import io
from posereg.bop.images import write_depth, write_mask
from posereg.bop.models import read_model, write_model_ply
from posereg.bop.types import ObjectModel
from posereg.fsutil import write_json
from posereg.geometry.colour import SurfaceColour, colour_correlation, colours_at, from_trimesh
from posereg.geometry.transforms import axis_angle, rotation_error_deg
from posereg.methods.base import View
from posereg.methods.registry import make_method

K = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _box(size=(120.0, 80.0, 40.0)) -> trimesh.Trimesh:
    return trimesh.creation.box(size).subdivide_to_size(8.0)


def _painted(mesh: trimesh.Trimesh, colour_of) -> ObjectModel:
    """An ObjectModel of ``mesh`` whose vertex colours are ``colour_of(vertices) → (V, 3)`` in [0, 1]."""
    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    colour = SurfaceColour(corners=colour_of(V)[F])
    d = float(np.linalg.norm(V.max(0) - V.min(0)))
    return ObjectModel(obj_id=1, vertices=V, faces=F, diameter=d, colour=colour)


def _render(model: ObjectModel, T: np.ndarray, gain=(0.8, 0.9, 1.1), offset=0.05):
    """Depth (H, W) mm, mask and an RGB image (H, W, 3) uint8 of the model at pose T, the image's colours the
    model's under a per-channel gain and offset (the camera's exposure and white balance)."""
    V = model.vertices @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32)))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    rays = np.concatenate([np.zeros_like(dirs), dirs], -1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    depth = np.where(hit, t_hit, 0.0).astype(np.float32)
    face = np.where(hit, ans["primitive_ids"].numpy(), 0).astype(np.int64)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], -1)
    assert model.colour is not None
    col = model.colour.at(face.ravel(), bary.reshape(-1, 3)).reshape(H, W, 3)
    rgb = np.clip(col * np.asarray(gain) + offset, 0, 1)
    rgb[~hit] = 0.3
    return depth, hit, (rgb * 255).astype(np.uint8)


def _pose(R: np.ndarray, z: float = 600.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [10.0, -5.0, z]
    return T


def _register(model: ObjectModel, depth, mask, rgb, init: np.ndarray, colour: bool) -> np.ndarray:
    from posereg.geometry.clouds import target_cloud

    target = target_cloud(depth, mask, K, model.size, np.random.default_rng(0))
    method = make_method("icp+icp", colour=colour)
    res = method.register(model, target, init, View(depth, mask, K, rgb))
    return res.transformation


def test_correlation_ignores_gain_and_offset_per_channel():
    rng = np.random.default_rng(0)
    model = rng.random((200, 3))
    image = model * [0.5, 1.2, 0.8] + [0.1, -0.05, 0.2]
    w = np.ones((2, 200))
    r = colour_correlation(model, np.stack([image, rng.random((200, 3))]), w)
    assert r[0] == pytest.approx(1.0, abs=1e-9)
    assert abs(r[1]) < 0.2  # unrelated colours
    assert (
        colour_correlation(model, image[None], np.zeros((1, 200)))[0] == 0.0
    )  # no point counts: no evidence


def test_the_gathered_correlation_is_the_masked_one():
    """ColourMatch gathers the samples on the mask (Silhouette.on_mask) instead of masking the poses × samples
    grid: the same correlation as projecting every sample (Silhouette.project) and weighing those seen on
    the mask's inner pixels, for poses near and far from the truth (break it: a sign in the facing test)."""
    from posereg.geometry.colour import chromaticity
    from posereg.geometry.surface import surface_cloud
    from posereg.methods.verify import ColourMatch, Silhouette

    model = _painted(_box(), _halves)
    T = _pose(axis_angle(np.array([1.0, 0.3, 0.2]), 0.6))
    depth, mask, rgb = _render(model, T)
    sil = Silhouette(View(depth, mask, K, rgb), 20.0, 5.0)
    cloud = surface_cloud(model, 2.0, 4000, 0)
    pts, nrm = np.asarray(cloud.points), np.asarray(cloud.normals)
    cols = colours_at(model.vertices, model.faces, model.colour, pts)
    match = ColourMatch(sil, rgb, pts, nrm, cols, 1.5, 1.0, 0.1)
    rng = np.random.default_rng(0)
    poses = np.stack([T] + [T @ _pose(axis_angle(rng.normal(size=3), a), 0.0) for a in (0.2, 1.0, 2.5, 3.1)])
    poses[1:, :3, 3] = T[:3, 3] + rng.normal(0, 5, (4, 3))
    _, seen, off, (cu, cv) = sil.project(pts, nrm, poses)
    on = seen & (off == 0) & (sil.inset()[cv, cu] > 1.0)
    dense = colour_correlation(chromaticity(cols), match.image[cv, cu], on.astype(float), 0.1)
    np.testing.assert_allclose(match.correlation(poses), dense, atol=1e-9)
    assert dense[0] > 0.9 and on.sum(1).min() >= 20  # the truth matches; every pose was compared


def test_one_colour_model_gives_no_evidence():
    rng = np.random.default_rng(1)
    flat = np.full((300, 3), 0.6) + rng.normal(0, 0.002, (300, 3))  # a one-colour object, scan noise
    image = rng.random((1, 300, 3))
    assert abs(colour_correlation(flat, image, np.ones((1, 300)))[0]) < 0.1


def test_vertex_coloured_ply_round_trip(tmp_path):
    mesh = _box()
    V = np.asarray(mesh.vertices)
    rgb = np.where(V[:, :1] > 0, [200, 30, 30], [20, 40, 220]).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.c_[rgb, np.full(len(V), 255)])
    path = tmp_path / "obj_000001.ply"
    path.write_bytes(mesh.export(file_type="ply"))
    model = read_model(path, 1)
    assert model.colour is not None
    pts = np.array([[60.0, 0.0, 0.0], [-60.0, 0.0, 0.0]])  # the +x and −x faces' centres
    col = colours_at(model.vertices, model.faces, model.colour, pts)
    np.testing.assert_allclose(
        col, [[200 / 255, 30 / 255, 30 / 255], [20 / 255, 40 / 255, 220 / 255]], atol=1e-6
    )


def test_textured_obj_with_mtl(tmp_path):
    from PIL import Image

    mesh = trimesh.creation.box((100.0, 100.0, 100.0))
    # each vertex's u from its x: the texture's left half is red, its right half blue
    uv = np.c_[(mesh.vertices[:, 0] > 0) * 0.5 + 0.25, np.full(len(mesh.vertices), 0.5)]
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = [255, 0, 0]
    tex[:, 4:] = [0, 0, 255]
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    mesh.export(tmp_path / "cube.obj")
    model = read_model(tmp_path / "cube.obj", 1)
    assert model.colour is not None and model.colour.image is not None
    col = colours_at(
        model.vertices, model.faces, model.colour, np.array([[-50.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    )
    np.testing.assert_allclose(col, [[1, 0, 0], [0, 0, 1]], atol=1e-6)


def _bop_textured_ply(folder, with_texture: bool = True):
    """BOP's textured PLY (YCB-V, HOPE): texture_u / texture_v per vertex and a TextureFile comment; the
    texture's left half red, its right half blue, mapped onto the cube's −x and +x halves."""
    from PIL import Image

    mesh = trimesh.creation.box((100.0, 100.0, 100.0))
    V, F = mesh.vertices, mesh.faces
    uv = np.c_[(V[:, 0] > 0) * 0.5 + 0.25, np.full(len(V), 0.5)]
    if with_texture:
        tex = np.zeros((8, 8, 3), np.uint8)
        tex[:, :4], tex[:, 4:] = [255, 0, 0], [0, 0, 255]
        Image.fromarray(tex).save(folder / "obj_000001.png")
    head = ["ply", "format ascii 1.0", "comment TextureFile obj_000001.png", f"element vertex {len(V)}"]
    head += [f"property float {k}" for k in ("x", "y", "z", "texture_u", "texture_v")]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    rows = [f"{a} {b} {c} {u} {v}" for (a, b, c), (u, v) in zip(V, uv, strict=True)]
    rows += [f"3 {i} {j} {k}" for i, j, k in F]
    (folder / "obj_000001.ply").write_text("\n".join(head + rows) + "\n")
    return folder / "obj_000001.ply"


def test_textured_ply_as_bop_writes_it(tmp_path):
    model = read_model(_bop_textured_ply(tmp_path), 1)
    assert model.colour is not None and model.colour.image is not None
    col = colours_at(model.vertices, model.faces, model.colour, np.array([[-50.0, 0, 0], [50.0, 0, 0]]))
    np.testing.assert_allclose(col, [[1, 0, 0], [0, 0, 1]], atol=1e-6)


def test_missing_texture_is_no_colour_not_a_crash(tmp_path):
    model = read_model(_bop_textured_ply(tmp_path, with_texture=False), 1)
    assert model.colour is None and len(model.faces) == 12


def test_uncoloured_mesh_has_no_colour(tmp_path):
    path = tmp_path / "obj_000001.ply"
    write_model_ply(path, np.asarray(_box().vertices), np.asarray(_box().faces))
    assert read_model(path, 1).colour is None
    assert from_trimesh(trimesh.creation.box()) is None


def _halves(V: np.ndarray) -> np.ndarray:
    """A print only colour tells from its 180° turns: a red +x half with a green stripe, a blue −x half."""
    col = np.where(V[:, :1] > 0, [0.8, 0.15, 0.1], [0.1, 0.2, 0.8])
    col[(V[:, 1] > 15) & (V[:, 0] > 0)] = [0.1, 0.8, 0.2]
    return col


@pytest.mark.parametrize("colour", [True, False])
def test_colour_picks_the_box_flip_depth_cannot(colour):
    """A box started at its 180° turn about z fits the depth exactly; only the colour term turns it back
    (break it: with colour off the pose stays turned, so both directions are asserted)."""
    model = _painted(_box(), _halves)
    R = axis_angle(np.array([1.0, 0.3, 0.2]), 0.6)
    T = _pose(R)
    depth, mask, rgb = _render(model, T)
    flip = np.eye(4)
    flip[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.pi)
    est = _register(model, depth, mask, rgb, T @ flip, colour)
    err = rotation_error_deg(est[:3, :3], T[:3, :3])
    if colour:
        assert err < 2.0 and np.linalg.norm(est[:3, 3] - T[:3, 3]) < 3.0
    else:
        assert err > 170.0


def _striped_can() -> ObjectModel:
    """A cylinder (z its axis) whose print varies all round it: only colour tells its turns apart."""
    can = trimesh.creation.cylinder(radius=40.0, height=120.0, sections=96).subdivide_to_size(6.0)

    def stripes(V: np.ndarray) -> np.ndarray:
        a = np.arctan2(V[:, 1], V[:, 0])
        return np.c_[0.5 + 0.4 * np.sin(a), 0.5 + 0.4 * np.cos(2 * a), 0.3 + 0.3 * (a > 1.0)]

    return _painted(can, stripes)


def test_colour_turns_a_can_about_its_axis():
    """A cylinder's turn about its axis leaves depth unchanged; the print's stripes set it to within a few
    degrees (the 30° turns, then the ± sweep)."""
    model = _striped_can()
    T = _pose(axis_angle(np.array([1.0, 0.0, 0.0]), 1.2), z=550.0)
    depth, mask, rgb = _render(model, T)
    turn = np.eye(4)
    turn[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(70.0))
    est = _register(model, depth, mask, rgb, T @ turn, True)
    assert rotation_error_deg(est[:3, :3], T[:3, :3]) < 4.0
    depth_only = _register(model, depth, mask, rgb, T @ turn, False)
    assert rotation_error_deg(depth_only[:3, :3], T[:3, :3]) > 40.0


def test_the_sweep_goes_all_round_the_axis():
    """Started 150° round the can's axis with no turn let in (margin 9), the final sweep alone brings the pose
    back: it tries every axis step before its ± steps (break it: the ± steps alone reach 17.5°)."""
    from posereg.geometry.clouds import target_cloud

    model = _striped_can()
    T = _pose(axis_angle(np.array([1.0, 0.0, 0.0]), 1.2), z=550.0)
    depth, mask, rgb = _render(model, T)
    turn = np.eye(4)
    turn[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(150.0))
    method = make_method("icp+icp", colour=True)
    method.config = replace(method.config, colour_turn_margin=9.0)
    target = target_cloud(depth, mask, K, model.size, np.random.default_rng(0))
    est = method.register(model, target, T @ turn, View(depth, mask, K, rgb)).transformation
    assert rotation_error_deg(est[:3, :3], T[:3, :3]) < 4.0


def test_no_model_colour_leaves_the_depth_path_as_it_was():
    """A model without colour: the image changes nothing, to the bit."""
    coloured = _painted(_box(), _halves)
    plain = replace(coloured, colour=None)
    T = _pose(axis_angle(np.array([0.2, 1.0, 0.1]), 0.7))
    depth, mask, rgb = _render(coloured, T)
    init = T.copy()
    init[:3, 3] += [8.0, -6.0, 5.0]
    with_rgb = _register(plain, depth, mask, rgb, init, True)
    without = _register(plain, depth, mask, None, init, True)
    np.testing.assert_array_equal(with_rgb, without)


@pytest.mark.parametrize("colour", [True, False])
def test_the_turn_about_the_axis_is_fixed_only_for_the_print(colour, monkeypatch):
    """A can's alignment steps leave its turn about the axis alone only when the colour term runs; without it
    every step is the depth-only one (break it: the axis fixed whenever one is found)."""
    import posereg.methods.refine as refine

    seen: list = []
    real = refine.align_batch

    def spy(*a, fixed_axes=None, **k):
        seen.append(fixed_axes)
        return real(*a, fixed_axes=fixed_axes, **k)

    monkeypatch.setattr(refine, "align_batch", spy)
    model = _striped_can()
    T = _pose(axis_angle(np.array([1.0, 0.0, 0.0]), 1.2), z=550.0)
    depth, mask, rgb = _render(model, T)
    _register(model, depth, mask, rgb, T, colour)
    assert seen and all((f is not None) == colour for f in seen)
    if colour:  # the can's own axis, found in the mesh: z
        assert all(np.abs(np.abs(f[0]) - [0.0, 0.0, 1.0]).max() < 0.05 for f in seen)


def test_view_refuses_a_colour_image_of_another_size():
    from posereg.errors import PoseregError

    with pytest.raises(PoseregError, match="colour image"):
        View(np.ones((4, 5)), np.ones((4, 5), bool), np.eye(3), np.zeros((4, 6, 3), np.uint8))


@pytest.fixture(scope="module")
def flipped_frame(tmp_path_factory) -> dict:
    """A painted box rendered with its RGB, its model as a vertex-coloured PLY, and an init at its 180° turn
    about z (where depth alone stays)."""
    d = tmp_path_factory.mktemp("colour-frame")
    model = _painted(_box(), _halves)
    T = _pose(axis_angle(np.array([1.0, 0.3, 0.2]), 0.6))
    depth, mask, rgb = _render(model, T)
    flip = np.eye(4)
    flip[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.pi)
    init = T @ flip
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    V = model.vertices
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=(_halves(V) * 255).astype(np.uint8))
    files = {k: d / n for k, n in [("depth", "depth.png"), ("mask", "mask.png"), ("rgb", "rgb.png")]}
    files["model"] = d / "obj_000001.ply"
    files["init"] = d / "init.json"
    write_depth(files["depth"], depth, 1.0)
    write_mask(files["mask"], mask)
    from posereg.viz import write_png

    write_png(files["rgb"], rgb)
    files["model"].write_bytes(mesh.export(file_type="ply"))
    write_json(files["init"], {"R": init[:3, :3].tolist(), "t": init[:3, 3].tolist()})
    return {"files": files, "T": T, "depth": depth, "rgb": rgb}


def _cli_pose(files: dict, tmp_path, *extra) -> dict:
    from posereg.cli import main

    out = tmp_path / "pose.json"
    args = [
        "register",
        files["depth"],
        files["mask"],
        files["model"],
        "--K",
        ",".join(map(str, K[[0, 1, 0, 1], [0, 1, 2, 2]])),
    ]
    args += ["--method", "icp", "--init", files["init"], "--out", out, *extra]
    assert main([str(a) for a in args]) == 0
    return io.load_json(out)


def test_register_rgb_turns_the_flip_and_records_it(flipped_frame, tmp_path):
    f, T = flipped_frame["files"], flipped_frame["T"]
    with_rgb = _cli_pose(f, tmp_path, "--rgb", f["rgb"])
    assert with_rgb["colour"] is True and with_rgb["rgb"] == str(f["rgb"])
    assert rotation_error_deg(np.array(with_rgb["R"]), T[:3, :3]) < 2.0
    off = _cli_pose(f, tmp_path, "--rgb", f["rgb"], "--no-colour")
    assert off["colour"] is False
    assert rotation_error_deg(np.array(off["R"]), T[:3, :3]) > 170.0
    depth_only = _cli_pose(f, tmp_path)
    assert depth_only["colour"] is False and depth_only["R"] == off["R"] and depth_only["t"] == off["t"]


def test_register_records_no_colour_for_a_one_colour_model(flipped_frame, tmp_path, capsys):
    f = dict(flipped_frame["files"])
    mesh = trimesh.load(f["model"], process=False)
    # one red with a little noise: colour the model reads (an exactly uniform one reads as none), no print
    noise = np.random.default_rng(0).integers(-4, 5, (len(mesh.vertices), 3))
    red = np.c_[np.clip([200, 40, 40] + noise, 0, 255), np.full(len(mesh.vertices), 255)].astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=red)
    f["model"] = tmp_path / "obj_000002.ply"
    f["model"].write_bytes(mesh.export(file_type="ply"))
    capsys.readouterr()
    assert read_model(f["model"], 2).colour is not None
    one = _cli_pose(f, tmp_path, "--rgb", f["rgb"])  # the image is given, but the model has no print
    assert one["colour"] is False and "not used (depth only)" in capsys.readouterr().out
    depth_only = _cli_pose(f, tmp_path)
    assert (one["R"], one["t"]) == (depth_only["R"], depth_only["t"])  # what depth alone finds


def test_register_refuses_an_rgb_of_another_size(flipped_frame, tmp_path, capsys):
    from posereg.cli import main
    from posereg.viz import write_png

    f = flipped_frame["files"]
    small = tmp_path / "small.png"
    write_png(small, flipped_frame["rgb"][:240, :320])
    args = ["register", f["depth"], f["mask"], f["model"], "--K", "572.4,573.6,320,240", "--rgb", small]
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "small.png" in err[0] and "320x240" in err[0] and "Traceback" not in err[0]


def test_bench_rows_pair_colour_on_and_off(tmp_path, monkeypatch):
    """bench.colour's rows: the same method with the colour term on and off, and nothing else changed; a
    real set that is not here is said, not dropped."""
    import bench.colour as bc

    on, off = bc.make("icp24+icp", True), bc.make("icp24+icp", False)
    assert on.config.colour_weight > 0 and off.config.colour_weight == 0
    assert replace(on.config, colour_weight=0.0) == off.config and on.name == off.name
    monkeypatch.setattr(bc, "SHARED", tmp_path)
    found, notes = bc.bench_sets(["ycbv", "lmo"], tmp_path)
    assert found == [] and [n.split(" (")[0] for n in notes] == ["not run: ycbv", "not run: lmo"]
    with pytest.raises(SystemExit, match="unknown set"):
        bc.bench_sets(["nope"], tmp_path)


@pytest.mark.parametrize("colour", [True, False])
def test_prepare_synth_colour_options(tmp_path, colour):
    """``prepare synth``: painted models by default (--no-colour: none), plus N shape-symmetric objects."""
    from posereg.cli import main

    out = tmp_path / "synth"
    args = [
        "prepare",
        "synth",
        "--out",
        out,
        "--scenes",
        "1",
        "--images-per-scene",
        "1",
        "--symmetric-objects",
        "1",
    ]
    assert main([str(a) for a in args + ([] if colour else ["--no-colour"])]) == 0
    plys = sorted((out / "models").glob("obj_*.ply"))
    assert len(plys) == 6  # the 5 procedural objects and one symmetric one
    assert all((read_model(p, 1).colour is not None) == colour for p in plys)


def test_bop_export_refuses_a_colour_image_of_another_camera(tmp_path, capsys):
    """A split whose rgb/ is not in the depth frame: one line naming the file and exit 2 before any work;
    with --no-colour the images are never read."""
    from test_pipeline import write_tiny_bop

    from posereg.cli import main
    from posereg.viz import write_png

    root = write_tiny_bop(tmp_path / "tiny")
    for im in (0, 1, 3):
        write_png(root / "test" / "000000" / "rgb" / f"{im:06d}.png", np.zeros((240, 320, 3), np.uint8))
    args = [
        "bop-export",
        "--root",
        root,
        "--dataset",
        "tiny",
        "--method",
        "icp+icp",
        "--out",
        tmp_path / "r.csv",
    ]
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rgb/000000.png" in err[0] and "320x240" in err[0]
    assert not (tmp_path / "r.csv").exists()
    assert main([str(a) for a in [*args, "--no-colour"]]) == 0
