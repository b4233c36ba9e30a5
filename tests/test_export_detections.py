"""``bop-export --detections``: masks from a detector instead of GT masks (BOP's default detections)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pipeline import write_tiny_bop

from posereg.bop.dataset import BopDataset
from posereg.bop.detections import rle_encode
from posereg.bop.images import read_mask
from posereg.bop.results import read_results
from posereg.cli import main
from posereg.geometry.clouds import erode


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_tiny_bop(tmp_path_factory.mktemp("dets") / "tiny")


def _detections(root, path, change=lambda m: m, score=1.0) -> list[dict]:
    """One detection per readable GT mask_visib of the test split, its mask passed through ``change``."""
    ds = BopDataset(root, "tiny")
    out = []
    for im, gts in ds.scene_gt("test", 0).items():
        for gi, g in enumerate(gts):
            p = ds.mask_path("test", 0, im, gi)
            try:
                mask = read_mask(p, (480, 640))
            except Exception:
                continue
            seg = rle_encode(change(mask))
            out.append(
                {
                    "scene_id": 0,
                    "image_id": im,
                    "category_id": g.obj_id,
                    "score": score,
                    "bbox": [0, 0, 1, 1],
                    "time": 0.05,
                    "segmentation": seg,
                }
            )
    path.write_text(json.dumps(out))
    return out


def _export(root, out, *extra) -> int:
    return main(["bop-export", "--root", str(root), "--method", "icp", "--out", str(out), *extra])


def _rows(path) -> list[tuple]:
    return _rows_of(read_results(path))


def _rows_of(estimates) -> list[tuple]:
    return sorted(
        (e.scene_id, e.im_id, e.obj_id, round(e.score, 6), *np.round(e.R.ravel(), 6), *np.round(e.t, 4))
        for e in estimates
    )


def test_detections_made_from_gt_masks_give_the_gt_masks_csv(root, tmp_path):
    assert _export(root, tmp_path / "gt.csv") == 0
    _detections(root, tmp_path / "dets.json")
    assert _export(root, tmp_path / "det.csv", "--detections", str(tmp_path / "dets.json")) == 0
    assert _rows(tmp_path / "det.csv") == _rows(tmp_path / "gt.csv")  # every column but the measured time
    record = json.loads((tmp_path / "det.csv.json").read_text())["run"]
    assert len(record["detections"]) == 64 and record["min_score"] is None  # the file's hash


def _errors(root, csv) -> dict[tuple[int, int], list[float]]:
    """Translation error (mm) of each row against the nearest GT instance of its object."""
    gts = BopDataset(root, "tiny").scene_gt("test", 0)
    out: dict[tuple[int, int], list[float]] = {}
    for e in read_results(csv):
        err = min(np.linalg.norm(g.t - e.t) for g in gts[e.im_id] if g.obj_id == e.obj_id)
        out.setdefault((e.im_id, e.obj_id), []).append(float(err))
    return out


def test_shifted_eroded_detections_degrade_gracefully_and_scores_combine(root, tmp_path):
    full = ["--hypotheses", "24", "--icp"]
    assert _export(root, tmp_path / "gt.csv", *full) == 0
    shifted = lambda m: erode(np.roll(m, (3, -2), axis=(0, 1)))  # noqa: E731
    _detections(root, tmp_path / "dets.json", shifted, score=0.6)
    assert _export(root, tmp_path / "det.csv", "--detections", str(tmp_path / "dets.json"), *full) == 0
    a, b = _errors(root, tmp_path / "gt.csv"), _errors(root, tmp_path / "det.csv")
    assert a.keys() == b.keys() and max(max(v) for v in a.values()) < 2.0
    diameters = BopDataset(root, "tiny").models_info
    for (im, obj), errs in b.items():  # the mask pull follows the mask: ~0.1 d here, still a usable pose
        assert max(errs) < 0.15 * diameters[obj]["diameter"], (im, obj, errs)
    # 0.6 × the fit's, below the detector's (exactly: test_each_row_scores_its_detection_times_the_fit)
    assert all(0.0 < e.score <= 0.6 for e in read_results(tmp_path / "det.csv"))


def test_each_row_scores_its_detection_times_the_fit(root, tmp_path):
    """Distinct detector confidences × a fit of 0.5 (CentroidPose): each row's score is exactly their
    product, not their minimum or either alone."""
    from test_pipeline import CentroidPose

    from posereg.export import export_dataset

    dets = _detections(root, tmp_path / "dets.json")
    for k, d in enumerate(dets):
        d["score"] = 0.3 + 0.1 * k
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    want: dict[tuple[int, int], list[float]] = {}

    def seen(inst, r) -> None:
        want.setdefault((inst.im_id, inst.obj_id), []).append(dets[inst.detection]["score"] * r.score)

    out = tmp_path / "det.csv"
    ds = BopDataset(root, "tiny")
    export_dataset(ds, "test", CentroidPose(), out, detections=tmp_path / "dets.json", on_result=seen)
    got: dict[tuple[int, int], list[float]] = {}
    for e in read_results(out):
        got.setdefault((e.im_id, e.obj_id), []).append(e.score)
    assert got.keys() == want.keys() and len(got) == 3
    for key, scores in got.items():
        assert sorted(scores) == pytest.approx(sorted(want[key]), rel=1e-5), key


def test_min_score_reports_targets_without_a_detection(root, tmp_path, capsys):
    _detections(root, tmp_path / "dets.json", score=0.3)
    assert (
        _export(root, tmp_path / "det.csv", "--detections", str(tmp_path / "dets.json"), "--min-score", "0.5")
        == 0
    )
    out = capsys.readouterr().out
    assert "no detection at or above score 0.5" in out and len(read_results(tmp_path / "det.csv")) == 0


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda d: d[0].update(image_id=77), "detection 0: scene 0 has no image 77"),
        (lambda d: d[0]["segmentation"].update(counts="0;;"), "detection 0: bad RLE"),
        (
            lambda d: d[0].update(segmentation=rle_encode(np.ones((10, 10), bool))),
            "detection 0: mask is 10x10",
        ),
        (lambda d: d[0].pop("score"), "detection 0: missing or malformed field"),
    ],
)
def test_bad_detections_are_one_line_and_exit_2(root, tmp_path, capsys, edit, problem):
    dets = _detections(root, tmp_path / "dets.json")
    edit(dets)
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    assert _export(root, tmp_path / "det.csv", "--detections", str(tmp_path / "dets.json")) == 2
    err = capsys.readouterr().err
    assert problem in err and str(tmp_path / "dets.json") in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "det.csv").exists()


def test_min_score_drops_the_estimates_below_it_and_says_so(root, tmp_path, capsys):
    """Without detections too: an estimate scored below --min-score is no row but a failure naming its
    score; the rows kept are the unfiltered run's at or above it, and a resumed run redoes nothing."""
    common = ["--icp", "--no-resume"]
    assert _export(root, tmp_path / "all.csv", *common) == 0
    every = read_results(tmp_path / "all.csv")
    cut = float(np.median([e.score for e in every]))
    capsys.readouterr()
    assert _export(root, tmp_path / "cut.csv", *common, "--min-score", f"{cut:.6f}") == 0
    out = capsys.readouterr().out
    kept = read_results(tmp_path / "cut.csv")
    want = sorted((e.scene_id, e.im_id, e.obj_id, e.score) for e in every if e.score >= float(f"{cut:.6f}"))
    assert sorted((e.scene_id, e.im_id, e.obj_id, e.score) for e in kept) == want
    assert 0 < len(kept) < len(every) and "is below the minimum score" in out
    assert _export(root, tmp_path / "cut.csv", "--icp", "--min-score", f"{cut:.6f}") == 0
    assert _rows(tmp_path / "cut.csv") == _rows_of(kept) and "0 rows written" in capsys.readouterr().out
