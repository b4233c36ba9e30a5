"""Both BOP targets files (localization bop19, detection bop24), the per-sensor layout and TIFF depth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from posereg.bop import BopDataset, ImageTarget, images, io, models
from posereg.bop.targets import file_task, read_task_targets, targets_task
from posereg.errors import PoseregError
from posereg.fsutil import write_json

BOP19 = [
    {"scene_id": 2, "im_id": 3, "obj_id": 1, "inst_count": 2},
    {"scene_id": 2, "im_id": 3, "obj_id": 5, "inst_count": 1},
    {"scene_id": 2, "im_id": 4, "obj_id": 1, "inst_count": 1},
]
BOP24 = [{"scene_id": 2, "im_id": 4}, {"scene_id": 2, "im_id": 3}, {"scene_id": 2, "im_id": 4}]


def _json(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def test_task_follows_the_file(tmp_path):
    loc, det = _json(tmp_path / "a.json", BOP19), _json(tmp_path / "b.json", BOP24)
    assert (file_task(loc), file_task(det)) == ("localization", "detection")
    task, targets = read_task_targets(det)
    assert task == "detection"
    assert targets == [ImageTarget(2, 4), ImageTarget(2, 3)]  # once each, first-seen order
    task, targets = read_task_targets(loc)
    assert task == "localization"
    assert [(t.im_id, t.obj_id, t.inst_count) for t in targets] == [(3, 1, 2), (3, 5, 1), (4, 1, 1)]
    # an explicit task: a localization file's images serve a detection run; the converse is refused
    task, targets = read_task_targets(loc, "detection")
    assert (task, targets) == ("detection", [ImageTarget(2, 3), ImageTarget(2, 4)])
    with pytest.raises(PoseregError, match=f"^{det}: names images only"):
        targets_task(det, "localization")
    with pytest.raises(PoseregError, match="unknown task 'pose'"):
        targets_task(det, "pose")


def test_localization_reader_names_a_detection_file(tmp_path):
    # before: "malformed target entry (KeyError: 'obj_id')"
    det = _json(tmp_path / "test_targets_bop24.json", BOP24)
    with pytest.raises(PoseregError, match="6D detection targets file"):
        io.read_targets(det)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ([{"scene_id": 1, "im_id": 2}, {"scene_id": 1, "im_id": 3, "obj_id": 1}], "target 1 names obj_id"),
        ([{"scene_id": 1}], "target 0 lacks 'im_id'"),
        ([{"scene_id": 1, "im_id": "x"}], "not an integer"),
        ({"scene_id": 1}, "expected a JSON list"),
        ([3], "target 0 is not a JSON object"),
    ],
)
def test_bad_targets_files(tmp_path, data, match):
    p = _json(tmp_path / "t.json", data)
    with pytest.raises(PoseregError, match=match) as e:
        read_task_targets(p)
    assert str(e.value).startswith(str(p))


def _sensor_root(tmp_path: Path, sensor: str, depth: np.ndarray, ext: str) -> Path:
    """A one-image BOP24 layout: scene_camera_<sensor>.json, scene_gt(_info)_<sensor>.json,
    depth_<sensor>/000000<ext>, mask_visib_<sensor>/, and the classic files beside them holding other
    numbers (so reading the wrong ones shows)."""
    root = tmp_path / "ipd"
    box = trimesh.creation.box((40.0, 30.0, 20.0))
    models.write_model_ply(root / "models" / "obj_000001.ply", box.vertices, box.faces)
    write_json(root / "models" / "models_info.json", {"1": {"diameter": 53.85}})
    scene = root / "test" / "000000"
    cam = {"cam_K": [1000, 0, 32, 0, 1000, 24, 0, 0, 1], "depth_scale": 0.5}
    write_json(scene / f"scene_camera_{sensor}.json", {"0": cam})
    write_json(scene / "scene_camera.json", {"7": {**cam, "depth_scale": 1.0}})
    pose = {"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 600]}
    write_json(scene / f"scene_gt_{sensor}.json", {"0": [pose]})
    write_json(scene / "scene_gt.json", {"7": [pose, pose]})
    info = {"px_count_valid": 9, "px_count_visib": 9, "visib_fract": 0.75}
    write_json(scene / f"scene_gt_info_{sensor}.json", {"0": [info]})
    (scene / f"depth_{sensor}").mkdir()
    assert cv2.imwrite(str(scene / f"depth_{sensor}" / f"000000{ext}"), depth)
    write_json(root / "test_targets_bop24.json", [{"scene_id": 0, "im_id": 0}])
    return root


@pytest.mark.parametrize(
    ("dtype", "ext"),
    [(np.uint16, ".png"), (np.uint16, ".tif"), (np.float32, ".tif")],
    ids=["png16", "tif16", "tif32"],
)
def test_sensor_layout_and_tiff_depth(tmp_path, dtype, ext):
    stored = np.zeros((48, 64), dtype)
    stored[10:20, 10:30] = 1200  # × depth_scale 0.5 = 600 mm
    if dtype == np.float32:
        stored[0, 0] = np.nan  # a float sensor's missing pixel
    root = _sensor_root(tmp_path, "photoneo", stored, ext)
    ds = BopDataset(root, "ipd")  # the preset's evaluation sensor: photoneo
    assert ds.sensor == "photoneo"
    cams = ds.scene_camera("test", 0)
    assert list(cams) == [0] and cams[0].depth_scale == 0.5
    assert len(ds.scene_gt("test", 0)[0]) == 1
    assert ds.scene_gt_info("test", 0)[0][0].visib_fract == 0.75
    assert ds.mask_path("test", 0, 0, 0).parent.name == "mask_visib_photoneo"
    assert ds.image_path("test", 0, 0, "depth").name == f"000000{ext}"
    assert ds.has_depth("test")
    depth = ds.depth("test", 0, 0, cams[0])
    assert depth.dtype == np.float32
    assert depth[15, 15] == 600.0
    assert depth[0, 0] == 0.0 and np.count_nonzero(depth) == 200
    assert ds.image_targets() == [ImageTarget(0, 0)]
    # "" reads the classic names beside them: another camera file, another image
    classic = BopDataset(root, "ipd", sensor="")
    assert list(classic.scene_camera("test", 0)) == [7]
    assert not classic.has_depth("test")


def test_image_targets_fall_back_and_check_images(tmp_path):
    root = _sensor_root(tmp_path, "xyz", np.full((48, 64), 1000, np.uint16), ".png")
    ds = BopDataset(root, "ipd", sensor="xyz")
    (root / "test_targets_bop24.json").unlink()
    assert ds.image_targets() == [ImageTarget(0, 0)]  # no targets file: every image with GT
    bad = _json(tmp_path / "t.json", [{"scene_id": 0, "im_id": 5}])
    with pytest.raises(PoseregError, match="image 5: no such image .*scene_camera_xyz.json"):
        ds.image_targets(path=bad)


def test_depth_refuses_other_types(tmp_path):
    p8 = tmp_path / "d8.tif"
    cv2.imwrite(str(p8), np.full((4, 4), 7, np.uint8))
    with pytest.raises(PoseregError, match="16-bit PNG or TIFF, or a float TIFF, got uint8"):
        images.read_depth(p8)
    neg = tmp_path / "neg.tif"
    cv2.imwrite(str(neg), np.full((4, 4), -1.0, np.float32))
    with pytest.raises(PoseregError, match="negative"):
        images.read_depth(neg)
