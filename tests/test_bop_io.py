"""BOP readers and writers (posereg.bop.io, posereg.bop.dataset) on small files written in tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from posereg.bop import PRESETS, BopDataset, images, io, models
from posereg.errors import PoseregError
from posereg.fsutil import write_json

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-real" / "lmo"
YCBV = Path(__file__).resolve().parents[2] / "shared" / "data" / "ycbv-real" / "ycbv"


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _raises_naming(path: Path, fn, *args, match: str = ""):
    """The call raises PoseregError whose one-line message starts with the file and says ``match``."""
    with pytest.raises(PoseregError) as e:
        fn(*args)
    msg = str(e.value)
    assert msg.startswith(str(path)), msg
    assert "\n" not in msg
    assert match in msg, msg
    return msg


# --- JSON ---------------------------------------------------------------------------------------


def test_load_json_refuses_nan_and_infinity(tmp_path):
    for bad in ('{"1": {"diameter": NaN}}', '{"a": Infinity}', "[-Infinity]"):
        p = _write(tmp_path / "x.json", bad)
        _raises_naming(p, io.load_json, p, match="non-finite")


def test_load_json_missing_and_malformed(tmp_path):
    _raises_naming(tmp_path / "none.json", io.load_json, tmp_path / "none.json", match="not found")
    p = _write(tmp_path / "bad.json", "{1: 2")
    _raises_naming(p, io.load_json, p, match="invalid JSON")


def test_models_info_reads_diameter_and_symmetries(tmp_path):
    sym = np.eye(4)
    sym[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    sym[:3, 3] = [0.0, 0.0, 5.0]
    info = {
        "1": {"diameter": 102.1, "min_x": -37.9, "symmetries_discrete": [sym.ravel().tolist()]},
        "2": {"diameter": 50.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
    }
    p = _write(tmp_path / "models_info.json", json.dumps(info))
    out = io.read_models_info(p)
    assert sorted(out) == [1, 2]
    assert out[1]["diameter"] == 102.1 and out[1]["min_x"] == -37.9
    np.testing.assert_array_equal(out[1]["symmetries_discrete"][0], sym)
    np.testing.assert_array_equal(out[2]["symmetries_continuous"][0]["axis"], [0, 0, 1])
    assert out[2]["symmetries_discrete"] == []


@pytest.mark.parametrize(
    "info, match",
    [
        ({"1": {"min_x": 0}}, "no diameter"),
        ({"1": {"diameter": -3}}, "diameter -3"),
        ({"1": {"diameter": "big"}}, "not a number"),
        ({"x": {"diameter": 3}}, "not an integer id"),
        ({"1": {"diameter": 3, "symmetries_discrete": [[1, 0, 0]]}}, "expected 16"),
        ({"1": {"diameter": 3, "symmetries_continuous": [{"offset": [0, 0, 0]}]}}, "no axis"),
    ],
)
def test_models_info_bad_entries(tmp_path, info, match):
    p = _write(tmp_path / "models_info.json", json.dumps(info))
    _raises_naming(p, io.read_models_info, p, match=match)


def test_scene_camera_gt_and_gt_info(tmp_path):
    K = [572.4114, 0, 325.2611, 0, 573.57043, 242.04899, 0, 0, 1]
    cam = _write(tmp_path / "scene_camera.json", json.dumps({"3": {"cam_K": K, "depth_scale": 0.1}}))
    cams = io.read_scene_camera(cam)
    assert list(cams) == [3]
    assert cams[3].fx == 572.4114 and cams[3].cy == 242.04899 and cams[3].depth_scale == 0.1
    R = [0.1, 0.2, 0.97, 0.9, -0.4, 0.0, 0.4, 0.9, -0.2]  # real GT: not exactly orthonormal, kept as given
    gt = _write(
        tmp_path / "scene_gt.json",
        json.dumps({"3": [{"obj_id": 5, "cam_R_m2c": R, "cam_t_m2c": [1.5, -2, 700]}]}),
    )
    poses = io.read_scene_gt(gt)
    assert poses[3][0].obj_id == 5
    np.testing.assert_array_equal(poses[3][0].R, np.reshape(R, (3, 3)))  # row-major
    np.testing.assert_array_equal(poses[3][0].t, [1.5, -2, 700])
    entry = {"bbox_obj": [1, 2, 3, 4], "bbox_visib": [1, 2, 3, 3], "px_count_all": 100}
    entry |= {"px_count_valid": 90, "px_count_visib": 80, "visib_fract": 0.8}
    info = io.read_scene_gt_info(_write(tmp_path / "scene_gt_info.json", json.dumps({"3": [entry]})))
    e = info[3][0]
    assert (e.px_count_valid, e.px_count_visib, e.visib_fract, e.bbox_obj) == (90, 80, 0.8, [1, 2, 3, 4])


@pytest.mark.parametrize(
    "name, data, match",
    [
        ("scene_camera.json", {"0": {"depth_scale": 1}}, "no cam_K"),
        ("scene_camera.json", {"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0]}}, "expected 9"),
        ("scene_camera.json", {"0": {"cam_K": [0, 0, 1, 0, 1, 1, 0, 0, 1]}}, "focal length"),
        ("scene_camera.json", {"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1], "depth_scale": 0}}, "depth_scale"),
        ("scene_gt.json", {"0": [{"obj_id": 1, "cam_R_m2c": [1] * 9}]}, "lacks 'cam_t_m2c'"),
        ("scene_gt.json", {"0": [{"obj_id": 1, "cam_R_m2c": [1] * 8, "cam_t_m2c": [0] * 3}]}, "expected 9"),
        ("scene_gt.json", {"0": ["not a dict"]}, "not a JSON object"),
        ("scene_gt_info.json", {"0": [{"px_count_valid": 1, "visib_fract": 1.0}]}, "px_count_visib"),
        ("test_targets_bop19.json", [{"scene_id": 1, "im_id": 2}], "a 6D detection targets file"),
        (
            "test_targets_bop19.json",
            [{"scene_id": 1, "im_id": 2, "obj_id": 1}, {"scene_id": 1}],
            "malformed target",
        ),
    ],
)
def test_scene_files_bad_entries(tmp_path, name, data, match):
    p = _write(tmp_path / name, json.dumps(data))
    reader = {
        "scene_camera.json": io.read_scene_camera,
        "scene_gt.json": io.read_scene_gt,
        "scene_gt_info.json": io.read_scene_gt_info,
        "test_targets_bop19.json": io.read_targets,
    }[name]
    _raises_naming(p, reader, p, match=match)


def test_targets(tmp_path):
    data = [
        {"scene_id": 2, "im_id": 3, "obj_id": 1, "inst_count": 1},
        {"scene_id": 2, "im_id": 3, "obj_id": 5},
    ]
    t = io.read_targets(_write(tmp_path / "t.json", json.dumps(data)))
    assert [(x.scene_id, x.im_id, x.obj_id, x.inst_count) for x in t] == [(2, 3, 1, 1), (2, 3, 5, 1)]


def test_parse_K_forms():
    K4 = io.parse_K([500, 510, 320, 240])
    np.testing.assert_array_equal(K4, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(io.parse_K(K4.ravel()), K4)
    with pytest.raises(PoseregError, match="4 .* or 9 numbers"):
        io.parse_K([1, 2, 3])
    with pytest.raises(PoseregError, match="not numbers"):
        io.parse_K(["a", "b", "c", "d"])


# --- images -------------------------------------------------------------------------------------


def test_depth_round_trip_with_scale(tmp_path):
    rng = np.random.default_rng(0)
    depth = np.round(rng.uniform(400, 1500, (48, 64)), 1).astype(np.float32)  # mm, 0.1 mm steps
    depth[0, :5] = 0  # missing measurements stay 0
    p = tmp_path / "depth" / "000000.png"
    images.write_depth(p, depth, depth_scale=0.1)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[3, 7] == round(depth[3, 7] * 10)
    back = images.read_depth(p, depth_scale=0.1)
    assert back.dtype == np.float32 and back.shape == (48, 64)
    np.testing.assert_allclose(back, depth, atol=1e-3)
    assert np.all(back[0, :5] == 0)


def test_depth_bad_inputs(tmp_path):
    _raises_naming(tmp_path / "no.png", images.read_depth, tmp_path / "no.png", match="not found")
    p8 = tmp_path / "d8.png"
    cv2.imwrite(str(p8), np.full((4, 4), 100, np.uint8))
    _raises_naming(p8, images.read_depth, p8, match="16-bit")
    p0 = tmp_path / "d0.png"
    cv2.imwrite(str(p0), np.zeros((4, 4), np.uint16))
    _raises_naming(p0, images.read_depth, p0, match="all zero")
    prgb = tmp_path / "drgb.png"
    cv2.imwrite(str(prgb), np.full((4, 4, 3), 100, np.uint16))
    _raises_naming(prgb, images.read_depth, prgb, match="single-channel")
    junk = _write(tmp_path / "junk.png", "not a png")
    _raises_naming(junk, images.read_depth, junk, match="unreadable")


def test_mask_round_trip_and_size_check(tmp_path):
    m = np.zeros((48, 64), bool)
    m[10:20, 5:30] = True
    p = tmp_path / "mask" / "000000_000000.png"
    images.write_mask(p, m)
    np.testing.assert_array_equal(images.read_mask(p, shape=(48, 64)), m)
    _raises_naming(p, images.read_mask, p, (480, 640), match="mask is 64x48, depth is 640x480")
    rgba = np.zeros((48, 64, 4), np.uint8)
    rgba[..., 3] = 255  # opaque everywhere: alpha must not count as mask
    rgba[m, 1] = 200
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    np.testing.assert_array_equal(images.read_mask(tmp_path / "rgba.png"), m)


def test_read_image_returns_rgb(tmp_path):
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV order
    cv2.imwrite(str(tmp_path / "x.png"), bgr)
    assert images.read_image(tmp_path / "x.png")[0, 0].tolist() == [0, 0, 255]


# --- models -------------------------------------------------------------------------------------


def test_model_ply_round_trip_in_mm(tmp_path):
    box = trimesh.creation.box((100.0, 60.0, 20.0))
    p = tmp_path / "models" / "obj_000001.ply"
    models.write_model_ply(p, box.vertices, box.faces)
    m = models.read_model(p, 1, {"diameter": 118.3, "symmetries_discrete": [], "symmetries_continuous": []})
    assert (m.obj_id, m.diameter, m.path) == (1, 118.3, p)
    np.testing.assert_allclose(m.vertices, box.vertices, atol=1e-5)
    np.testing.assert_array_equal(m.faces, box.faces)
    assert m.size == pytest.approx(50.0)  # max |vertex|: the outlier cut of docs/DESIGN.md §2
    auto = models.read_model(p, 1)  # without models_info: diameter from the vertices
    assert auto.diameter == pytest.approx(np.linalg.norm([100, 60, 20]), rel=1e-6)


def test_non_mesh_ply_is_refused(tmp_path):
    p = tmp_path / "points.ply"
    p.write_bytes(trimesh.PointCloud(np.random.default_rng(0).random((30, 3))).export(file_type="ply"))
    _raises_naming(p, models.read_model, p, 1, match="not a triangle mesh")
    junk = _write(tmp_path / "junk.ply", "hello")
    _raises_naming(junk, models.read_model, junk, 1, match="cannot read mesh")
    _raises_naming(tmp_path / "none.ply", models.read_model, tmp_path / "none.ply", 1, match="not found")


# --- dataset layout -----------------------------------------------------------------------------


def _tiny_root(tmp_path: Path) -> Path:
    root = tmp_path / "lmo"
    box = trimesh.creation.box((40.0, 30.0, 20.0))
    models.write_model_ply(root / "models" / "obj_000001.ply", box.vertices, box.faces)
    write_json(root / "models" / "models_info.json", {"1": {"diameter": 53.85}})
    scene = root / "test" / "000002"
    write_json(
        scene / "scene_camera.json", {"3": {"cam_K": [500, 0, 32, 0, 500, 24, 0, 0, 1], "depth_scale": 1}}
    )
    pose = {"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500]}
    write_json(scene / "scene_gt.json", {"3": [pose, {**pose, "obj_id": 7}]})
    write_json(root / "test_targets_bop19.json", [{"scene_id": 2, "im_id": 3, "obj_id": 1, "inst_count": 1}])
    return root


def test_dataset_paths_and_unknown_obj_id(tmp_path):
    ds = BopDataset(_tiny_root(tmp_path), "lmo")
    assert ds.preset.erode_mask and ds.preset.train_dataset == "lm"
    assert ds.obj_ids == [1] and ds.scene_ids("test") == [2]
    assert ds.model(1).diameter == 53.85
    assert ds.mask_path("test", 2, 3, 1).name == "000003_000001.png"
    assert ds.mask_path("test", 2, 3, 1, visib=False).parent.name == "mask"
    assert ds.image_path("test", 2, 3, "depth") == ds.root / "test" / "000002" / "depth" / "000003.png"
    assert [(t.obj_id, t.inst_count) for t in ds.targets("test")] == [(1, 1)]
    assert [(t.obj_id, t.inst_count) for t in ds.all_targets("test")] == [(1, 1), (7, 1)]
    _raises_naming(ds.root / "models" / "models_info.json", ds.model, 7, match="unknown obj_id 7")
    with pytest.raises(PoseregError, match="split 'train_pbr' not found"):
        ds.scene_ids("train_pbr")
    with pytest.raises(PoseregError, match="dataset root not found"):
        BopDataset(tmp_path / "nowhere")


def test_presets_match_design():
    assert PRESETS["lmo"].train_splits == ("train_pbr",) and PRESETS["lmo"].train_dataset == "lm"
    assert PRESETS["lm"].erode_mask and PRESETS["lmo"].erode_mask and not PRESETS["ycbv"].erode_mask
    assert PRESETS["tudl"].train_splits[:2] == ("train_real", "train_render")  # then the toolkit's train_pbr
    assert PRESETS["ycbv"].train_splits[:2] == ("train_real", "train_pbr")  # then train_synt
    assert PRESETS["lm"].K == (572.4114, 573.57043, 325.2611, 242.04899)
    assert PRESETS["tudl"].K == (515.0, 515.0, 321.566, 214.08)
    primesense = {"tless", "hb"}  # the toolkit's default test images of T-LESS and HB: test_primesense/
    assert all(p.test_split == "test" for n, p in PRESETS.items() if n not in primesense)


@pytest.mark.skipif(not LMO.is_dir(), reason="../shared/data/lmo-real absent")
def test_real_lmo_files_read():
    ds = BopDataset(LMO, "lmo")
    assert ds.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    cam = ds.scene_camera("test", 2)[3]
    assert cam.fx == pytest.approx(572.4114) and cam.depth_scale == 1.0
    depth = ds.depth("test", 2, 3, cam)
    assert depth.shape == (480, 640) and 300 < np.median(depth[depth > 0]) < 2000
    gts = ds.scene_gt("test", 2)[3]
    assert len(gts) == 8
    det = [np.linalg.det(g.R) for g in gts]  # real GT: |det − 1| up to ~3e-3, accepted as is
    assert max(abs(d - 1) for d in det) < 5e-3
    info = ds.scene_gt_info("test", 2)[3]
    assert info[0].visib_fract == pytest.approx(0.19964507542147295)
    mask = images.read_mask(ds.mask_path("test", 2, 3, 0), shape=depth.shape)
    assert mask.sum() == info[0].px_count_visib
    model = ds.model(1)
    assert len(model.faces) > 100 and model.diameter == pytest.approx(ds.models_info[1]["diameter"])
    assert len(ds.models_info[10]["symmetries_discrete"]) > 0  # eggbox (10) is symmetric in BOP


@pytest.mark.skipif(not YCBV.is_dir(), reason="../shared/data/ycbv-real absent")
def test_real_ycbv_depth_scale():
    ds = BopDataset(YCBV, "ycbv")
    cam = ds.scene_camera("train_real", 0)[min(ds.scene_camera("train_real", 0))]
    assert cam.depth_scale == pytest.approx(0.1)
    im = min(ds.scene_gt("train_real", 0))
    depth = ds.depth("train_real", 0, im, cam)
    assert 300 < np.median(depth[depth > 0]) < 2500  # mm, after × 0.1
