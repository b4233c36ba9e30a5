"""The synthetic BOP writer: complete layout read back by posereg.bop, GT poses reproduce masks and depth."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from posereg.bop import BopDataset
from posereg.bop import io as bio
from posereg.bop.images import read_mask
from posereg.bop.models import write_model_ply
from posereg.errors import PoseregError
from posereg.geometry.render import DepthRenderer
from posereg.synth import generate_dataset
from posereg.synth.writer import CLUTTERED, LM_K, SceneSettings

LMO_MODELS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-real" / "lmo" / "models"
SPLITS = ("train", "test")


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """The default (noisy) dataset, tiny: 1 scene × 2 images per split."""
    out = tmp_path_factory.mktemp("synth") / "ds"
    calls = []
    summary = generate_dataset(
        out, scenes=1, images_per_scene=2, seed=0, progress=lambda d, t: calls.append((d, t))
    )
    return out, summary, calls


@pytest.fixture(scope="module")
def noisy_plain(tmp_path_factory):
    """The same dataset without colour: the same depth, masks and GT, with the meshes as generated (the
    painted PLYs are the same surfaces refined to ~20k vertices, too many for the Python rasteriser)."""
    out = tmp_path_factory.mktemp("synth_plain") / "ds"
    generate_dataset(out, scenes=1, images_per_scene=2, seed=0, colour=False)
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """Perfect depth and exact masks: 1 scene × 2 images of the train split."""
    out = tmp_path_factory.mktemp("synth_clean") / "ds"
    generate_dataset(out, scenes=1, images_per_scene=2, seed=1, splits=("train",), noise=None, colour=False)
    return out


def _instances(ds: BopDataset, split: str):
    """Yield (scene_id, im_id, gt_index, GTPose, GTInfo, Camera) over a split."""
    for sid in ds.scene_ids(split):
        cams, gts, infos = ds.scene_camera(split, sid), ds.scene_gt(split, sid), ds.scene_gt_info(split, sid)
        assert set(cams) == set(gts) == set(infos)
        for im_id in sorted(gts):
            assert len(gts[im_id]) == len(infos[im_id])
            for g, (gt, info) in enumerate(zip(gts[im_id], infos[im_id], strict=True)):
                yield sid, im_id, g, gt, info, cams[im_id]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _rasterise(V: np.ndarray, F: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Independent silhouette: every pixel centre (j, i) (BOP/OpenCV convention) inside some projected
    triangle, by edge functions (no ray casting): (480, 640) bool."""
    Vc = V @ R.T + t  # (V, 3)
    uv = Vc[:, :2] / Vc[:, 2:3] * np.diag(K)[:2] + K[:2, 2]  # (V, 2) continuous pixel coordinates
    img = np.zeros((480, 640), bool)
    for a, b, c in uv[F]:  # each (2,)
        lo = np.maximum(np.floor(np.minimum(np.minimum(a, b), c)).astype(int), 0)
        hi = np.minimum(np.ceil(np.maximum(np.maximum(a, b), c)).astype(int), [639, 479])
        if np.any(hi < lo):
            continue
        x, y = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))  # (h, w)
        e = [(q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]) for p, q in ((a, b), (b, c), (c, a))]
        inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
        img[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1] |= inside
    return img


def test_layout_is_complete_and_reads_with_posereg_bop(noisy):
    out, summary, _ = noisy
    ds = BopDataset(out, "synth")
    assert summary["objects"] == ds.obj_ids == [1, 2, 3, 4, 5]
    cam = bio.load_json(out / "camera.json")
    assert (cam["width"], cam["height"]) == (640, 480) and cam["fx"] == pytest.approx(572.4114)
    for obj_id in ds.obj_ids:
        info = ds.models_info[obj_id]
        for key in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
            assert key in info
        assert info["symmetries_discrete"] == [] and info["symmetries_continuous"] == []
        m, me = ds.model(obj_id), ds.model(obj_id, eval=True)
        assert (ds.root / "models_eval" / f"obj_{obj_id:06d}.ply").is_file()
        np.testing.assert_allclose(m.vertices, me.vertices)
        assert 50 <= info["diameter"] <= 400
        np.testing.assert_allclose(
            m.vertices.min(0), [info["min_x"], info["min_y"], info["min_z"]], atol=1e-4
        )
    for split in SPLITS:
        assert ds.scene_ids(split) == [0]
        n = 0
        for sid, im_id, g, gt, _info, camera in _instances(ds, split):
            n += 1
            np.testing.assert_allclose(camera.K, LM_K)
            assert camera.depth_scale == 1.0
            assert gt.obj_id in ds.obj_ids
            depth = ds.depth(split, sid, im_id, camera)  # uint16 PNG → mm
            assert depth.shape == (480, 640) and 0.5 < (depth > 0).mean() < 1.0
            assert (ds.image_path(split, sid, im_id, "rgb")).is_file()
            for visib in (False, True):
                read_mask(ds.mask_path(split, sid, im_id, g, visib=visib), depth.shape)
            np.testing.assert_allclose(gt.R @ gt.R.T, np.eye(3), atol=1e-9)
            assert 300 < gt.t[2] < 1800  # objects 0.5–1.5 m away, give or take their layout
        per_image = [len(v) for v in ds.scene_gt(split, 0).values()]
        assert all(3 <= k <= 5 for k in per_image)
        assert all(len({p.obj_id for p in v}) == len(v) for v in ds.scene_gt(split, 0).values())  # each once
        assert summary["splits"][split] == {"scenes": 1, "images": 2, "instances": n}


def test_gt_poses_reproduce_the_masks(noisy_plain):
    """Re-rendering each GT pose (models and poses read back from the files) gives mask/ (IoU > 0.98),
    and so does an independent triangle rasteriser."""
    ds = BopDataset(noisy_plain, "synth")
    renderer = DepthRenderer(LM_K, 640, 480)
    checked = 0
    for split in SPLITS:
        for sid, im_id, g, gt, info, camera in _instances(ds, split):
            model = ds.model(gt.obj_id)
            mask = read_mask(ds.mask_path(split, sid, im_id, g, visib=False))
            rendered = renderer.render([(model.vertices, model.faces)], [(gt.R, gt.t)])[0] > 0
            assert _iou(rendered, mask) > 0.98
            if info.px_count_all >= 1000:
                assert _iou(_rasterise(model.vertices, model.faces, gt.R, gt.t, camera.K), mask) > 0.995
                checked += 1
    assert checked >= 5


def test_gt_info_is_consistent_with_the_masks_and_depth(noisy):
    out, _, _ = noisy
    ds = BopDataset(out, "synth")
    k = np.ones((7, 7), np.uint8)
    for split in SPLITS:
        for sid, im_id, g, _gt, info, camera in _instances(ds, split):
            mask = read_mask(ds.mask_path(split, sid, im_id, g, visib=False))
            visib = read_mask(ds.mask_path(split, sid, im_id, g, visib=True))
            depth = ds.depth(split, sid, im_id, camera)
            assert info.px_count_all == mask.sum()
            assert info.px_count_valid == (mask & (depth > 0)).sum()
            assert info.px_count_visib <= info.px_count_all
            assert info.visib_fract == pytest.approx(info.px_count_visib / max(info.px_count_all, 1))
            # mask_visib is the exact visible part moved by ≤ 2 px and eroded/dilated by ≤ 1 px
            assert not (visib & ~cv2.dilate(mask.astype(np.uint8), k).astype(bool)).any()
            if info.px_count_visib > 1000:
                assert 0.75 < visib.sum() / info.px_count_visib < 1.35
            x, y, w, h = info.bbox_obj
            ys, xs = np.nonzero(mask)
            if len(xs) and x > 0 and x + w < 640 and y > 0 and y + h < 480:  # not truncated: exact
                assert [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1] == [x, y, w, h]
            elif len(xs):  # truncated: the box holds the in-image part and reaches past a border
                assert x <= xs.min() and y <= ys.min() and x + w > xs.max() and y + h > ys.max()
                assert x < 0 or y < 0 or x + w > 640 or y + h > 480


def test_clean_depth_agrees_with_gt_poses_and_exact_visible_masks(clean):
    """Without noise, depth at mask_visib pixels is the GT-posed model's depth, to PNG rounding."""
    ds = BopDataset(clean, "synth")
    renderer = DepthRenderer(LM_K, 640, 480)
    for sid, im_id, g, gt, info, camera in _instances(ds, "train"):
        model = ds.model(gt.obj_id)
        visib = read_mask(ds.mask_path("train", sid, im_id, g, visib=True))
        mask = read_mask(ds.mask_path("train", sid, im_id, g, visib=False))
        assert visib.sum() == info.px_count_visib and not (visib & ~mask).any()
        x, y, w, h = info.bbox_visib
        if info.px_count_visib:
            ys, xs = np.nonzero(visib)
            assert [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1] == [x, y, w, h]
        d_model = renderer.render([(model.vertices, model.faces)], [(gt.R, gt.t)])[0]
        d_image = ds.depth("train", sid, im_id, camera)
        assert np.abs(d_image[visib] - d_model[visib]).max() <= 0.5 + 1e-3
        assert (d_image[mask & ~visib] < d_model[mask & ~visib] + 0.5).all()  # occluded: something in front


def test_objects_rest_on_the_support_plane(clean):
    ds = BopDataset(clean, "synth")
    cams = ds.scene_camera("train", 0)
    raw = bio.load_json(clean / "train" / "000000" / "scene_camera.json")
    for _sid, im_id, _g, gt, _info, _camera in _instances(ds, "train"):
        R_w2c = np.reshape(raw[str(im_id)]["cam_R_w2c"], (3, 3))
        t_w2c = np.asarray(raw[str(im_id)]["cam_t_w2c"])
        V = ds.model(gt.obj_id).vertices @ gt.R.T + gt.t  # (V, 3) camera frame
        Vw = (V - t_w2c) @ R_w2c  # world frame, z up, plane top at z = 0
        assert 0.0 <= Vw[:, 2].min() <= 5.0 + 1e-6
        cam_height = (-R_w2c.T @ t_w2c)[2]
        assert cam_height > 0  # the camera looks down from above
    assert len(cams) == 2


def test_test_targets_list_the_visible_instances(noisy):
    out, summary, _ = noisy
    ds = BopDataset(out, "synth")
    targets = {(t.scene_id, t.im_id, t.obj_id) for t in ds.targets("test")}
    expected = {
        (sid, im_id, gt.obj_id)
        for sid, im_id, _, gt, info, _ in _instances(ds, "test")
        if info.visib_fract >= 0.1
    }
    assert targets == expected and summary["targets"] == len(expected) > 0


def test_progress_and_determinism(noisy, noisy_plain, tmp_path):
    _, _, calls = noisy
    assert calls == [(i, 4) for i in range(1, 5)]
    out, same = noisy_plain, tmp_path / "same"  # colour's own determinism: tests/test_synth_colour.py
    generate_dataset(same, scenes=1, images_per_scene=2, seed=0, colour=False)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(same) for p in same.rglob("*") if p.is_file())
    for rel in files:
        assert (out / rel).read_bytes() == (same / rel).read_bytes(), rel
    other = tmp_path / "other"
    generate_dataset(other, scenes=1, images_per_scene=1, seed=7, splits=("test",), colour=False)
    a = (out / "test/000000/depth/000000.png").read_bytes()
    assert a != (other / "test/000000/depth/000000.png").read_bytes()
    assert (out / "models/obj_000001.ply").read_bytes() != (other / "models/obj_000001.ply").read_bytes()


def test_refuses_bad_input_and_overwrites_only_when_asked(noisy, tmp_path):
    out, _, _ = noisy
    with pytest.raises(PoseregError, match="not empty"):
        generate_dataset(out, scenes=1, images_per_scene=1)
    with pytest.raises(PoseregError, match="models folder not found"):
        generate_dataset(tmp_path / "a", models_dir=tmp_path / "nope")
    (tmp_path / "empty_models").mkdir()
    with pytest.raises(PoseregError, match="no obj_NNNNNN.ply"):
        generate_dataset(tmp_path / "b", models_dir=tmp_path / "empty_models")
    with pytest.raises(PoseregError, match="non-negative integer"):
        generate_dataset(tmp_path / "c", scenes=-1)
    target = tmp_path / "d"
    generate_dataset(target, scenes=1, images_per_scene=1, splits=("train",), colour=False)
    (target / "stale.txt").write_text("old")
    summary = generate_dataset(
        target, scenes=1, images_per_scene=1, splits=("test",), overwrite=True, colour=False
    )
    assert not (target / "stale.txt").exists() and not (target / "train").exists()
    assert (target / "test_targets_bop19.json").is_file() and summary["splits"]["test"]["images"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folders left


@pytest.mark.skipif(not LMO_MODELS.is_dir(), reason="shared LM-O data not available")
def test_with_bop_models_folder(tmp_path):
    out = tmp_path / "lmo_synth"
    summary = generate_dataset(
        out, models_dir=LMO_MODELS, scenes=1, images_per_scene=1, splits=("test",), colour=False
    )
    ds = BopDataset(out, "synth")
    assert summary["objects"] == ds.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert bio.load_json(out / "models" / "models_info.json") == bio.load_json(
        LMO_MODELS / "models_info.json"
    )
    assert len(ds.models_info[10]["symmetries_discrete"]) > 0  # LM-O's symmetric eggbox/glue kept
    for obj_id in ds.obj_ids:
        name = f"obj_{obj_id:06d}.ply"
        assert (out / "models" / name).read_bytes() == (LMO_MODELS / name).read_bytes()
        assert (out / "models_eval" / name).read_bytes() == (
            LMO_MODELS.parent / "models_eval" / name
        ).read_bytes()
    eval_info = LMO_MODELS.parent / "models_eval" / "models_info.json"
    assert (out / "models_eval" / "models_info.json").read_bytes() == eval_info.read_bytes()
    renderer = DepthRenderer(LM_K, 640, 480)
    gts = ds.scene_gt("test", 0)[0]
    assert 3 <= len(gts) <= 5
    for g, gt in enumerate(gts):
        model = ds.model(gt.obj_id)
        mask = read_mask(ds.mask_path("test", 0, 0, g, visib=False))
        assert _iou(renderer.render([(model.vertices, model.faces)], [(gt.R, gt.t)])[0] > 0, mask) > 0.98


@pytest.mark.skipif(not LMO_MODELS.is_dir(), reason="shared LM-O data not available")
def test_models_folder_without_models_info_gets_computed_diameters(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for name in ("obj_000001.ply", "obj_000005.ply", "obj_000009.ply"):
        (models / name).write_bytes((LMO_MODELS / name).read_bytes())
    out = tmp_path / "ds"
    generate_dataset(out, models_dir=models, scenes=1, images_per_scene=1, splits=("train",), colour=False)
    ours, theirs = BopDataset(out).models_info, bio.read_models_info(LMO_MODELS / "models_info.json")
    assert sorted(ours) == [1, 5, 9]
    for obj_id in ours:
        assert ours[obj_id]["diameter"] == pytest.approx(theirs[obj_id]["diameter"], rel=2e-3)
        assert ours[obj_id]["size_x"] == pytest.approx(theirs[obj_id]["size_x"], abs=0.01)


def test_table_top_objects_rest_on_a_face_and_targets_keep_the_visibility_range(tmp_path):
    import trimesh

    models = tmp_path / "models"
    models.mkdir()
    for i, ext in enumerate([(40.0, 80.0, 160.0), (60.0, 90.0, 120.0), (50.0, 50.0, 140.0)], start=1):
        box = trimesh.creation.box(extents=ext)
        write_model_ply(models / f"obj_{i:06d}.ply", np.asarray(box.vertices), np.asarray(box.faces))
    out = tmp_path / "tt"
    generate_dataset(
        out,
        models,
        scenes={"train": 0, "test": 1},
        images_per_scene={"train": 1, "test": 6},
        seed=2,
        table_top=True,
        visibility=(0.3, 0.7),
        obj_ids=[1, 2, 3],
        noise=None,
        colour=False,
    )
    ds = BopDataset(out, "synth")
    raw = bio.load_json(out / "test" / "000000" / "scene_camera.json")
    for _sid, im_id, _g, gt, _info, _camera in _instances(ds, "test"):
        R_w2c = np.reshape(raw[str(im_id)]["cam_R_w2c"], (3, 3))
        t_w2c = np.asarray(raw[str(im_id)]["cam_t_w2c"])
        Vw = (ds.model(gt.obj_id).vertices @ gt.R.T + gt.t - t_w2c) @ R_w2c  # world frame, z up
        low = Vw[:, 2] - Vw[:, 2].min()
        assert (low < 0.5).sum() >= 4  # a whole face on the table, not a corner or an edge
    visib = {(sid, im, gt.obj_id): info.visib_fract for sid, im, _, gt, info, _ in _instances(ds, "test")}
    targets = ds.targets("test")
    assert targets and all(0.3 <= visib[(t.scene_id, t.im_id, t.obj_id)] <= 0.7 for t in targets)


# The camera of the first test image (seed 0, 3 objects) as the code before the split drew it, when the
# elevation range was inferred from the occluders: 1–3 (no visibility range) → 30–80°, else 15–40°.
OLD_ELEVATION = {"default": 57.36664833633306, "visibility": 28.68332416816653}


@pytest.mark.parametrize(
    ("kwargs", "elevation"),
    [
        ({}, OLD_ELEVATION["default"]),
        ({"visibility": (0.2, 0.9)}, OLD_ELEVATION["visibility"]),
        ({"scene": SceneSettings(elevation_deg=(70.0, 70.0))}, 70.0),
        ({"visibility": (0.2, 0.9), "scene": SceneSettings((2, 5), (50.0, 50.0))}, 50.0),
    ],
    ids=["default", "visibility", "explicit", "explicit-over-visibility"],
)
def test_camera_elevation_is_an_explicit_scene_setting(tmp_path, kwargs, elevation):
    assert SceneSettings() == SceneSettings(occluders=(1, 3), elevation_deg=(30.0, 80.0))
    assert SceneSettings(occluders=(2, 5), elevation_deg=(15.0, 40.0)) == CLUTTERED
    out = tmp_path / "ds"
    generate_dataset(
        out, scenes=1, images_per_scene=1, splits=("test",), n_objects=3, noise=None, colour=False, **kwargs
    )
    cam = bio.load_json(out / "test" / "000000" / "scene_camera.json")["0"]
    R_w2c = np.reshape(cam["cam_R_w2c"], (3, 3))  # row 3: the optical axis in the world, looking down
    # 1e-9°: the rounding of look_at's normalisations and of arcsin
    assert np.degrees(-np.arcsin(R_w2c[2, 2])) == pytest.approx(elevation, abs=1e-9)


def test_an_id_listed_twice_gives_repeated_instances_and_their_count(tmp_path):
    """``obj_ids`` with a repeat (bin picking: one part many times) places that model twice; the test
    target of an image counts its instances (inst_count), one target per object, as BOP's targets do."""
    from posereg.synth.layout import write_models
    from posereg.synth.meshes import make_models

    src = tmp_path / "src"
    write_models(src, make_models(2, np.random.default_rng(4)), None)
    out = tmp_path / "rep"
    generate_dataset(
        out,
        models_dir=src / "models",
        obj_ids=[1, 1, 2],
        scenes=1,
        images_per_scene=2,
        splits=("test",),
        colour=False,
    )
    ds = BopDataset(out, "synth")
    targets = bio.load_json(out / "test_targets_bop19.json")
    for im, gts in ds.scene_gt("test", 0).items():
        assert [g.obj_id for g in gts].count(1) == 2  # 3 models to place, 3 to 5 drawn: every one
        infos = ds.scene_gt_info("test", 0)[im]
        shown = [g.obj_id for g, i in zip(gts, infos, strict=True) if i.visib_fract >= 0.1]
        mine = {t["obj_id"]: t["inst_count"] for t in targets if t["im_id"] == im}
        assert mine == {o: shown.count(o) for o in set(shown)}
    assert bio.load_json(out / "models" / "models_info.json").keys() == {"1", "2"}
