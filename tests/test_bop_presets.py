"""BOP dataset presets (the toolkit's parameters), HOT3D refused, the generator's per-sensor / bop24 layout,
and which GT instances a localization target evaluates (the toolkit's k most visible)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers_metrics import synthetic_dataset

from posereg.bop.dataset import PRESETS, BopDataset, DatasetPreset, get_preset
from posereg.bop.images import read_mask
from posereg.bop.types import Estimate, ImageTarget, Target
from posereg.cli import main
from posereg.errors import PoseregError
from posereg.metrics.evaluate import evaluate
from posereg.metrics.protocol import vsd_delta
from posereg.synth import generate_dataset

WITH_DEPTH = (
    "lm", "lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv",
    "hopev2", "handal", "ipd", "xyzibd", "itoddmv",
)  # fmt: skip


def test_every_bop_dataset_with_depth_has_a_preset_with_the_toolkits_fields():
    assert set(WITH_DEPTH) | {"synth"} == set(PRESETS)
    for name in WITH_DEPTH:
        p = PRESETS[name]
        assert p.name == name and p.test_split.startswith("test") and p.train_splits
        assert len(p.image_size) == 2 and all(v > 0 for v in p.image_size)
        assert p.depth_range is None or 0 < p.depth_range[0] < p.depth_range[1]
        assert "depth" in p.modalities and (p.eval_modality is None or p.eval_modality in p.modalities)
    # LM as bop_toolkit_lib/dataset_params.py (cea62d6) and scripts/eval_bop19_pose.py give it
    lm = PRESETS["lm"]
    assert lm.test_split == "test" and lm.image_size == (640, 480)
    assert lm.depth_range == (600.90, 1102.35) and lm.vsd_delta == 15.0
    assert lm.sensor is None and lm.eval_modality is None and lm.modalities == ("rgb", "depth")
    assert PRESETS["tless"].test_split == "test_primesense" and PRESETS["tless"].image_size == (720, 540)
    assert (PRESETS["itodd"].vsd_delta, PRESETS["itodd"].modalities) == (5.0, ("gray", "depth"))
    assert [(PRESETS[n].sensor, PRESETS[n].eval_modality) for n in ("ipd", "xyzibd", "itoddmv")] == [
        ("photoneo", "rgb"),
        ("xyz", "gray"),
        ("3dlong", "gray"),
    ]


def test_vsd_delta_comes_from_the_preset_and_stays_what_ar_was_scored_with():
    assert [vsd_delta(n) for n in ("lmo", "ycbv", "tudl", "synth", "itodd")] == [15.0] * 4 + [5.0]
    assert vsd_delta("xyzibd") == 15.0 and vsd_delta("someone-elses") == 15.0  # no δ in the toolkit: 15
    PRESETS["lm-5"] = replace(PRESETS["lm"], name="lm-5", vsd_delta=5.0)
    try:
        assert vsd_delta("lm-5") == 5.0
    finally:
        del PRESETS["lm-5"]


def _root(path: Path) -> Path:
    (path / "test" / "000000").mkdir(parents=True)
    return path


def test_hot3d_is_refused_in_one_line_by_name_and_by_layout(tmp_path):
    with pytest.raises(PoseregError, match="^dataset hot3d: HOT3D has no depth images") as e:
        get_preset("hot3d")
    assert "\n" not in str(e.value)
    by_folder = _root(tmp_path / "hot3d")
    with pytest.raises(PoseregError, match="HOT3D has no depth images") as e:
        BopDataset(by_folder)
    assert str(e.value).startswith(str(by_folder))
    with pytest.raises(PoseregError, match="HOT3D has no depth"):
        BopDataset(_root(tmp_path / "bop"), "HOT3D")
    (tmp_path / "renamed" / "test_aria").mkdir(parents=True)  # its splits tell it under any name
    with pytest.raises(PoseregError, match="HOT3D has no depth"):
        BopDataset(tmp_path / "renamed", "lm")
    assert isinstance(get_preset("lm"), DatasetPreset) and BopDataset(tmp_path / "bop", "lm").name == "lm"


def test_hot3d_is_refused_by_the_commands(tmp_path, capsys):
    root = _root(tmp_path / "hot3d")
    csv = tmp_path / "m_hot3d-test.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    for argv in (["prepare", "hot3d", "--root", str(root)], ["evaluate", str(csv), "--root", str(root)]):
        assert main(argv) == 2
        out = capsys.readouterr()
        lines = [ln for ln in (out.out + out.err).splitlines() if ln.strip()]
        assert len(lines) == 1 and "HOT3D has no depth images" in lines[0], argv


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """One small dataset written twice with the same seed: the classic layout, and per sensor with
    test_targets_bop24.json."""
    base = tmp_path_factory.mktemp("layouts")
    kw = {
        "scenes": 1,
        "images_per_scene": {"train": 1, "test": 2},
        "seed": 4,
        "n_objects": 2,
        "colour": False,
    }
    generate_dataset(base / "classic", **kw)
    generate_dataset(base / "xyz", sensor="xyz", bop24_targets=True, **kw)
    return base / "classic", base / "xyz"


def test_the_per_sensor_dataset_reads_back_as_the_classic_one(layouts):
    classic_root, sensor_root = layouts
    classic, ds = BopDataset(classic_root, "synth"), BopDataset(sensor_root, "synth", sensor="xyz")
    scene = sensor_root / "test" / "000000"
    assert (scene / "scene_camera_xyz.json").is_file() and not (scene / "scene_camera.json").exists()
    for name in ("depth_xyz", "rgb_xyz", "mask_xyz", "mask_visib_xyz"):
        assert any((scene / name).iterdir()), name
    assert not BopDataset(sensor_root, "synth").has_depth("test")  # the classic names are not there
    for name in ("scene_camera", "scene_gt", "scene_gt_info"):
        assert (scene / f"{name}_xyz.json").read_bytes() == (
            classic.scene_dir("test", 0) / f"{name}.json"
        ).read_bytes()
    assert len(ds.scene_gt("test", 0)[1]) == len(ds.scene_gt_info("test", 0)[1]) >= 2
    cams = ds.scene_camera("test", 0)
    assert sorted(cams) == [0, 1]
    n_masks = 0
    for im_id, cam in cams.items():
        np.testing.assert_array_equal(cam.K, classic.scene_camera("test", 0)[im_id].K)
        np.testing.assert_array_equal(ds.depth("test", 0, im_id, cam), classic.depth("test", 0, im_id, cam))
        for g in range(len(ds.scene_gt("test", 0)[im_id])):
            for visib in (True, False):
                a = read_mask(ds.mask_path("test", 0, im_id, g, visib))
                np.testing.assert_array_equal(a, read_mask(classic.mask_path("test", 0, im_id, g, visib)))
                n_masks += 1
    assert n_masks >= 4
    assert ds.targets("test") == classic.targets("test")
    # train stays classic (as BOP24's train_pbr): the same files under the same names
    assert (sensor_root / "train" / "000000" / "scene_gt.json").read_bytes() == (
        classic_root / "train" / "000000" / "scene_gt.json"
    ).read_bytes()


def test_bop24_targets_name_every_test_image_only_on_request(layouts):
    classic_root, sensor_root = layouts
    assert not (classic_root / "test_targets_bop24.json").exists()
    entries = json.loads((sensor_root / "test_targets_bop24.json").read_text())
    assert entries == [{"im_id": 0, "scene_id": 0}, {"im_id": 1, "scene_id": 0}]
    ds = BopDataset(sensor_root, "synth", sensor="xyz")
    assert ds.image_targets() == [ImageTarget(0, 0), ImageTarget(0, 1)]


def test_a_bad_sensor_name_is_refused(tmp_path):
    with pytest.raises(PoseregError, match="sensor name is letters, digits and '-'"):
        generate_dataset(tmp_path / "x", scenes=1, images_per_scene=1, sensor="a/b")


# --- which GT instances a localization target evaluates ---------------------------------------------
# helpers_metrics: one object, three instances per image at visib_fract 0.9, 0.8 and 0.05.


def _at(ds: BopDataset, gt_ids: tuple[int, ...]) -> list[Estimate]:
    """One exact estimate at each named GT instance of image 0, the later ones scored higher."""
    gts = ds.scene_gt("test", 0)[0]
    return [Estimate(0, 0, 1, 0.5 + 0.1 * k, gts[g].R, gts[g].t) for k, g in enumerate(gt_ids)]


@pytest.mark.parametrize(
    ("inst_count", "at", "n_targets", "recall"),
    [
        (1, (1,), 1, 0.0),  # the target is the 0.9 instance; a hit on the 0.8 one counts nothing
        (3, (2, 1, 0), 3, 1.0),  # all three count, the 0.05 one too (a fixed 10 % rule: 2 targets)
        (3, (2,), 3, 1 / 3),  # a hit on the 0.05 instance alone (a fixed 10 % rule: 0 of 2)
        (2, (1, 0), 2, 1.0),  # BOP's own targets (inst_count = instances ≥ 10 %): both rules agree
    ],
)
def test_a_target_evaluates_its_inst_count_most_visible_instances(
    tmp_path, inst_count, at, n_targets, recall
):
    ds = synthetic_dataset(tmp_path / "synth", n_images=1)
    s = evaluate(_at(ds, at), ds, targets=[Target(0, 0, 1, inst_count)], metrics=("mssd",))
    assert s.n_targets == n_targets
    assert s.overall["mssd"] == pytest.approx(recall, abs=1e-12)  # every error is 0 or ≥ 1 diameter


def test_without_a_targets_file_the_targets_are_the_instances_at_least_10_percent_visible(tmp_path):
    ds = synthetic_dataset(tmp_path / "synth", n_images=1)
    (ds.root / "test_targets_bop19.json").unlink()
    assert ds.targets("test", visib_min=0.1) == [Target(0, 0, 1, 2)]
    assert ds.targets("test") == [Target(0, 0, 1, 3)]  # bop-export --all: every instance
    s = evaluate(_at(ds, (2,)), ds, metrics=("mssd",))
    assert s.n_targets == 2 and s.overall["mssd"] == 0.0
