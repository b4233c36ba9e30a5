"""The BOP 2024 6D detection task through ``bop-export`` and ``evaluate`` on the tiny generated split."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from csv import DictReader
from pathlib import Path

import numpy as np
import pytest
from test_pipeline import CentroidPose, write_tiny_bop

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.detections import rle_encode
from posereg.bop.images import read_mask
from posereg.bop.results import read_results, write_results
from posereg.bop.types import Estimate
from posereg.cli import main
from posereg.export import ORACLE, export_dataset, sidecar_path
from posereg.fsutil import write_json
from posereg.metrics.compute import local_store
from posereg.metrics.detection import map_difference, max_estimates_per_image
from posereg.metrics.detection_eval import detection_scores
from posereg.metrics.inputs import data_lines

KEYS = ("bop24_mAP_mssd", "bop24_mAP_mspd", "bop24_mAP_mssd_mm", "bop24_mAP", "bop25_mAP", "bop25_mAP_mm")
SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "depth", "mask_visib")
HIDDEN = (1, 2)  # (image, GT index) with visib_fract 0: an oracle detector does not see it


def _detection_root(root: Path) -> Path:
    """The tiny split with a test_targets_bop24.json in place of its bop19 file, and a scene_gt_info.json
    (every instance 0.9 visible, but HIDDEN: 0)."""
    write_tiny_bop(root)
    scene = root / "test" / "000000"
    gts = io.load_json(scene / "scene_gt.json")
    info = {
        im: [
            {"visib_fract": 0.0 if (int(im), j) == HIDDEN else 0.9, "px_count_valid": 1, "px_count_visib": 1}
            for j in range(len(g))
        ]
        for im, g in gts.items()
    }
    write_json(scene / "scene_gt_info.json", info)
    images = [{"scene_id": 0, "im_id": int(im)} for im in gts]
    write_json(root / "test_targets_bop24.json", images)
    (root / "test_targets_bop19.json").unlink()
    return root


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return _detection_root(tmp_path_factory.mktemp("det") / "tiny")


def _export(root: Path, out: Path, *extra: str) -> int:
    return main(["bop-export", "--root", str(root), "--method", "icp", "--out", str(out), *extra])


@pytest.fixture(scope="module")
def oracle_csv(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("oracle") / "icp_tiny-test.csv"
    assert _export(root, out, "--json", str(out.with_suffix(".run.json"))) == 0
    return out


def test_oracle_export_registers_every_visible_instance(oracle_csv, capsys):
    rows = read_results(oracle_csv)
    # image 0: obj 1, obj 2; image 1: obj 1 twice (its obj 2 is HIDDEN); image 2 has no depth, image 3's
    # mask is missing: failures, not rows
    assert Counter((e.im_id, e.obj_id) for e in rows) == {(0, 1): 1, (0, 2): 1, (1, 1): 2}
    run = json.loads(oracle_csv.with_suffix(".run.json").read_text())
    assert (run["targets"], run["instances"]) == (5, 5)  # the hidden instance is not attempted
    record = json.loads(sidecar_path(oracle_csv).read_text())["run"]
    assert (record["task"], record["detector"], record["max_per_image"]) == ("detection", ORACLE, 100)
    for im in (0, 1):  # one time per image, on every row
        assert len({e.time for e in rows if e.im_id == im}) == 1
    assert all(e.time > 0 for e in rows)


def test_oracle_export_resumes(root, oracle_csv, tmp_path):
    out = tmp_path / oracle_csv.name
    shutil.copy(oracle_csv, out)
    shutil.copy(sidecar_path(oracle_csv), sidecar_path(out))
    assert _export(root, out, "--json", str(tmp_path / "run.json")) == 0
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["images_resumed"] == 2 and run["rows"] == 0  # images 2 and 3 wait for their input files
    assert out.read_text() == oracle_csv.read_text()


def _made_results(root: Path, path: Path) -> None:
    """Per GT instance: its pose (scored at random), the pose 5 mm off (a TP at every MSSD threshold but
    the mm ones ≤ 4 mm), a pose 1 m off (a FP); every image's rows at its one time."""
    ds, rng = BopDataset(root, "tiny"), np.random.default_rng(3)
    rows = []
    for im, gts in ds.scene_gt("test", 0).items():
        for g in gts:
            for dt in (0.0, 5.0, 1000.0):
                rows.append(Estimate(0, im, g.obj_id, float(rng.random()), g.R, g.t + [dt, 0, 0], 0.5 + im))
    write_results(path, rows)


def test_evaluate_writes_the_toolkit_keys(root, oracle_csv, tmp_path, capsys):
    made = tmp_path / "made_tiny-test.csv"
    _made_results(root, made)
    assert main(["evaluate", str(oracle_csv), str(made), "--root", str(root), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "mAP MSSD" in printed and f"detector: {ORACLE}" in printed  # the oracle's CSV says so
    for csv in (oracle_csv, made):
        written = json.loads((tmp_path / csv.stem / "scores.json").read_text())
        ev = detection_scores(csv, BopDataset(root, "tiny"))
        assert set(written["scores"]) == {*KEYS, "bop24_average_time_per_image"}
        assert written["scores"] == ev.summary()
        assert written["per_object"]["1"]["mssd_mm"] == ev.map.per_object[1]["mssd_mm"]
        iv = ev.map.intervals["bop24_mAP"]
        assert written["intervals"]["bop24_mAP"] == pytest.approx(
            {"value": iv.value, "low": iv.low, "high": iv.high, "level": 0.95, "n_images": 4}
        )
    assert written["detector"] is None and 0 < written["scores"]["bop24_mAP"] < 1  # made: no sidecar
    ds = BopDataset(root, "tiny")
    d = map_difference(detection_scores(made, ds).map, detection_scores(oracle_csv, ds).map)
    assert written["intervals"]["bop24_mAP_minus_icp"] == pytest.approx(
        {"value": d.value, "low": d.low, "high": d.high, "level": 0.95, "n_images": 4}
    )
    assert f"− icp: {d.signed()} ({d.verdict}, paired)" in printed
    assert written["scores"]["bop24_average_time_per_image"] == pytest.approx(2.0)  # (0.5 + … + 3.5) / 4


@pytest.mark.parametrize("command", ["bop-export", "evaluate"])
def test_detection_file_with_localization_task_is_one_line(root, oracle_csv, tmp_path, capsys, command):
    bop24 = root / "test_targets_bop24.json"
    common = ["--root", str(root), "--task", "localization", "--targets", str(bop24)]
    if command == "bop-export":
        args = ["bop-export", *common, "--method", "icp", "--out", str(tmp_path / "x.csv")]
    else:
        args = ["evaluate", str(oracle_csv), *common]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {bop24}: names images only (a 6D detection targets file): no objects to localize"
    assert not (tmp_path / "x.csv").exists()


def _detections(root: Path, path: Path, scores: dict[tuple[int, int], float]) -> None:
    """A detection per (image, GT index) in ``scores``, its mask the GT mask_visib."""
    ds = BopDataset(root, "tiny")
    gts = ds.scene_gt("test", 0)
    out = []
    for (im, gi), score in scores.items():
        mask = read_mask(ds.mask_path("test", 0, im, gi), (480, 640))
        seg = rle_encode(mask)
        out.append(
            {
                "scene_id": 0,
                "image_id": im,
                "category_id": gts[im][gi].obj_id,
                "score": score,
                "segmentation": seg,
            }
        )
    path.write_text(json.dumps(out))


def test_each_image_keeps_its_top_estimates(root, tmp_path):
    dets = tmp_path / "dets.json"
    _detections(root, dets, {(0, 0): 0.9, (0, 1): 0.3, (1, 0): 0.5, (1, 1): 0.8})
    ds = BopDataset(root, "tiny")
    out = tmp_path / "centroid_tiny-test.csv"
    report = export_dataset(ds, "test", CentroidPose(), out, detections=dets, max_per_image=1)
    rows = read_results(out)
    # the fit scores 0.5 everywhere: each image keeps its best detection, detection 0.9 and 0.8
    assert [(e.im_id, e.score) for e in rows] == [(0, 0.45), (1, 0.4)]
    assert report.n_cut == 2 and report.task == "detection" and not report.oracle
    for e in rows:  # the image's time counts both instances registered, the cut one too
        assert e.time >= 2 * CentroidPose().network_s
    assert rows[1].t[0] > 0  # image 1's instance 1 (at x = +140 mm; instance 0 at -130 mm)


def test_the_toolkit_limit_per_dataset():
    assert (max_estimates_per_image("ipd"), max_estimates_per_image("xyzibd")) == (100, 200)


def test_per_sensor_split_end_to_end(root, oracle_csv, tmp_path):
    sensor = tmp_path / "tiny"
    shutil.copytree(root, sensor)
    scene = sensor / "test" / "000000"
    for name in SCENE_FILES:  # scene_camera.json → scene_camera_xyz.json, depth/ → depth_xyz/, …
        stem, dot, ext = name.partition(".")
        (scene / name).rename(scene / f"{stem}_xyz{dot}{ext}")
    out = tmp_path / oracle_csv.name
    assert _export(sensor, out, "--sensor", "xyz") == 0
    got, want = read_results(out), read_results(oracle_csv)
    assert [(e.im_id, e.obj_id, e.score) for e in got] == [(e.im_id, e.obj_id, e.score) for e in want]
    assert all(np.allclose(a.t, b.t) and np.allclose(a.R, b.R) for a, b in zip(got, want, strict=True))
    ev_dir = tmp_path / "ev"
    assert main(["evaluate", str(out), "--root", str(sensor), "--sensor", "xyz", "--out", str(ev_dir)]) == 0
    scores = json.loads((ev_dir / "scores.json").read_text())["scores"]
    expected = detection_scores(oracle_csv, BopDataset(root, "tiny")).summary()
    assert {k: scores[k] for k in KEYS} == {k: expected[k] for k in KEYS}


def test_errors_csv_holds_each_scored_estimates_error_to_every_instance_of_its_object(root, tmp_path):
    made = tmp_path / "made_tiny-test.csv"
    _made_results(root, made)  # poses 0 mm, 5 mm and 1 m off each instance: MSSD is that offset
    assert main(["evaluate", str(made), "--root", str(root), "--out", str(tmp_path / "ev")]) == 0
    with open(tmp_path / "ev" / "errors.csv", newline="") as f:
        rows = list(DictReader(f))
    ests, lines = read_results(made), data_lines(made)
    ds = BopDataset(root, "tiny")
    gts, store = ds.scene_gt("test", 0), local_store(ds)
    assert {np.linalg.norm(e.t - g.t) > store.get(g.obj_id).diameter for e in ests for g in gts[e.im_id]} == {
        True,
        False,
    }  # both kinds of pair are checked
    per = Counter((e.im_id, e.obj_id) for e in ests)
    n_gt = Counter((im, g.obj_id) for im, gs in gts.items() for g in gs)
    assert len(rows) == sum(n * n_gt[k] for k, n in per.items())  # every pair, once
    assert len({(r["est_row"], r["gt_id"]) for r in rows}) == len(rows)
    for r in rows:
        est, gt = ests[lines.index(int(r["est_row"]))], gts[int(r["im_id"])][int(r["gt_id"])]
        assert est.obj_id == gt.obj_id == int(r["obj_id"]) and float(r["score"]) == pytest.approx(est.score)
        off = np.linalg.norm(est.t - gt.t)  # as the toolkit: inf where the bounding spheres do not overlap
        want = off if off < store.get(gt.obj_id).diameter else np.inf
        assert float(r["mssd_mm"]) == pytest.approx(want, abs=1e-3)
        assert (float(r["mspd_px"]) < 1e-3) == bool(np.allclose(est.t, gt.t))


def test_a_metrics_subset_on_the_detection_task_is_refused(root, oracle_csv, tmp_path, capsys):
    argv = ["evaluate", str(oracle_csv), "--root", str(root), "--out", str(tmp_path / "ev")]
    assert main([*argv, "--metrics", "mssd"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --metrics applies to the localization task") and "\n" not in err
    assert not (tmp_path / "ev").exists()
    assert main([*argv, "--metrics", "rot,trans,add,vsd,mssd,mspd"]) == 0  # the default, spelled out


def test_the_detector_time_is_added_only_when_asked(root, tmp_path):
    dets = tmp_path / "dets.json"
    _detections(root, dets, {(0, 0): 0.9, (0, 1): 0.3})
    raw = json.loads(dets.read_text())
    for d, t in zip(raw, (0.125, 0.5), strict=True):  # a detector's file: one time per image (here two)
        d["time"] = t
    dets.write_text(json.dumps(raw))
    ds = BopDataset(root, "tiny")
    own = export_dataset(ds, "test", CentroidPose(), tmp_path / "a_tiny-test.csv", detections=dets)
    both = export_dataset(
        ds, "test", CentroidPose(), tmp_path / "b_tiny-test.csv", detections=dets, detector_time=True
    )
    assert own.n_rows == both.n_rows == 2
    (a,), (b,) = ({e.time for e in read_results(tmp_path / f"{k}_tiny-test.csv")} for k in "ab")
    assert b - a == pytest.approx(0.5, abs=0.05)  # the cloud times are measured again: a few ms apart


def test_bench_makes_detections_with_misses_and_false_ones(root):
    from bench.detection_task import make

    ds = BopDataset(root, "tiny")
    targets, exact = make(ds, "test", miss=0.0, false=0.0, seed=1)
    assert targets == [{"scene_id": 0, "im_id": im} for im in range(4)]
    # every instance with a visible pixel and a mask file: image 0's two, image 1's first two (its third is
    # HIDDEN), image 2's one; image 3's mask is missing
    assert [(d["image_id"], d["category_id"]) for d in exact] == [(0, 1), (0, 2), (1, 1), (1, 1), (2, 1)]
    mask = read_mask(ds.mask_path("test", 0, 1, 1), (480, 640))
    assert exact[3]["segmentation"] == rle_encode(mask) and 0.5 <= exact[3]["score"] <= 1.0
    _, wrong = make(ds, "test", miss=1.0, false=1.0, seed=1)  # every instance missed, and named wrongly
    assert [(d["image_id"], d["category_id"]) for d in wrong] == [(0, 2), (0, 1), (1, 2), (1, 2), (2, 2)]
    assert all(0.1 <= d["score"] <= 0.7 for d in wrong)
