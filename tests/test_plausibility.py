"""Inputs that lie (issue 33): a wrong depth scale, intrinsics, mesh units or mask is refused before
registration, on one line naming the file, unless ``--force``; correct frames are never refused."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_cli_register import KARG, K, drill_view

from posereg.bop.dataset import BopDataset
from posereg.bop.images import read_depth, read_mask, write_depth, write_mask
from posereg.bop.models import read_model, write_model_ply
from posereg.cli import main
from posereg.fsutil import write_json
from posereg.geometry.plausibility import implausible
from posereg.methods.base import RegistrationResult, View
from posereg.pipeline import MIN_MATCHES, MIN_SUPPORT_PX, flag_support

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REAL = [(SHARED / "ycbv-real" / "ycbv", "train_real"), (SHARED / "lmo-real" / "lmo", "test")]


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> dict:
    """The test drill on a table 1 m away: files (depth in 0.1 mm units, mask, model in mm, camera) and
    arrays (depth mm, mask, the model's diameter)."""
    d = tmp_path_factory.mktemp("lie")
    V, F, depth, label = drill_view()
    v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
    depth = np.where(depth > 0, depth, 1000.0 + 0.2 * v).astype(np.float32)  # (H, W) mm, table behind
    mask = label == 0
    files = {k: d / n for k, n in [("depth", "depth.png"), ("mask", "mask.png"), ("model", "obj_000001.ply")]}
    write_depth(files["depth"], depth, 0.1)
    write_mask(files["mask"], mask)
    write_model_ply(files["model"], V, F)
    write_model_ply(d / "model_cm.ply", V / 10.0, F)
    write_mask(d / "inverted.png", ~mask)
    patch = np.zeros_like(mask)
    patch[20:24, 20:24] = True  # 16 px of table, far from the drill
    write_mask(d / "patch.png", patch)
    write_json(d / "camera.json", {"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}})
    diameter = read_model(files["model"], 1).diameter
    return {"dir": d, **files, "depth_mm": depth, "mask_b": mask, "patch": patch, "diameter": diameter}


def test_a_correct_frame_passes_and_each_lie_is_named(frame):
    depth, mask, d = frame["depth_mm"], frame["mask_b"], frame["diameter"]
    assert implausible(depth, mask, K, d) is None
    assert implausible(depth * 0.01, mask, K, d)[0] == "depth"  # --depth-scale 0.001 for 0.1
    assert implausible(depth * 10, mask, K, d) is not None  # no --depth-scale for 0.1: 10× too far
    assert implausible(depth, ~mask, K, d)[0] == "mask"  # inverted
    assert implausible(depth, frame["patch"], K, d)[0] == "mask"  # 16 px off the object
    assert implausible(depth, mask, K, d / 10) is not None  # the mesh in cm
    assert implausible(depth, mask, K, d / 1000) is not None  # … in m
    assert implausible(depth, mask, K * np.array([[10, 1, 1], [1, 10, 1], [1, 1, 1]]), d) is not None  # K ×10


def test_float_tiff_depth_goes_through_the_check(frame, tmp_path):
    """BOP float TIFF depth (ITODD-MV) is read as value × depth_scale mm, as the toolkit reads it: the same
    frame stored in mm passes, stored in metres with depth_scale 1 it is 1000× too near and is refused."""
    depth, mask, d = frame["depth_mm"], frame["mask_b"], frame["diameter"]
    for name, stored, ok in (("mm.tif", depth, True), ("m.tif", depth / 1000.0, False)):
        assert cv2.imwrite(str(tmp_path / name), stored.astype(np.float32))
        read = read_depth(tmp_path / name, 1.0)
        assert (implausible(read, mask, K, d) is None) == ok, name
    assert implausible(read_depth(tmp_path / "m.tif", 1.0), mask, K, d)[0] == "depth"


def _digest(paths) -> dict:
    return {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


LIES = {  # case → (mask, model, options, the file the line names); forced, each registers but the first
    "depth scale 0.001 for 0.1": (None, None, ["--K", KARG, "--depth-scale", "0.001"], "depth"),
    "intrinsics with no depth scale": (None, None, ["--K", KARG], "depth"),
    "inverted mask": ("inverted.png", None, ["--camera", "camera.json"], "mask"),
    "16 px mask off the object": ("patch.png", None, ["--camera", "camera.json"], "mask"),
    "mesh in cm told mm": (None, "model_cm.ply", ["--camera", "camera.json", "--mesh-units", "mm"], "mask"),
}


@pytest.mark.parametrize("case", list(LIES))
def test_the_lie_is_one_line_naming_the_file_and_force_registers_with_a_warning(
    case, frame, tmp_path, capsys
):
    mask_name, model_name, opts, at_fault = LIES[case]
    d = frame["dir"]
    mask = d / mask_name if mask_name else frame["mask"]
    model = d / model_name if model_name else frame["model"]
    opts = [str(d / o) if o == "camera.json" else o for o in opts]
    args = ["register", str(frame["depth"]), str(mask), str(model), *opts, "--method", "icp"]
    inputs = [frame["depth"], mask, model, *[d / "camera.json"] * ("--camera" in opts)]
    before = _digest(inputs)
    assert main(args) == 2
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in out.err + out.out, lines
    assert str({"depth": frame["depth"], "mask": mask}[at_fault]) in lines[0] and "--force" in lines[0]
    pose = tmp_path / "pose.json"
    rc = main([*args, "--force", "--out", str(pose)])
    err = capsys.readouterr().err
    assert "warning:" in err and "--force registers anyway" not in err
    if case == "depth scale 0.001 for 0.1":  # 2 mm from the lens: ICP then finds nothing, and says so
        assert rc == 2 and "no correspondences" in err and not pose.exists()
    else:
        record = json.loads(pose.read_text())
        assert rc == 0 and len(record["warnings"]) == 1
        if case == "16 px mask off the object":  # 16 pixels fit any surface: said, and scored so
            assert record["reliable"] is False and "rests on 16 depth pixels" in record["reason"]
            assert record["score"] <= 0.16
    assert _digest(inputs) == before


def test_the_correct_frame_registers_with_no_warning(frame, tmp_path, capsys):
    pose = tmp_path / "pose.json"
    args = [frame["depth"], frame["mask"], frame["model"], "--camera", frame["dir"] / "camera.json"]
    assert main(["register", *map(str, args), "--method", "icp", "--out", str(pose)]) == 0
    record = json.loads(pose.read_text())
    assert "warning" not in capsys.readouterr().err and record["warnings"] == []
    assert record["reliable"] is True and record["reason"] is None


@pytest.mark.parametrize("n", [40, MIN_SUPPORT_PX, 3000])
def test_a_fit_on_too_few_depth_pixels_is_flagged_and_scored_down(n):
    depth, mask = np.zeros((60, 100)), np.zeros((60, 100), bool)
    depth.ravel()[:n], mask.ravel()[: n + 50] = 800.0, True  # 50 more mask pixels with no depth
    res = flag_support(RegistrationResult(np.eye(3), np.zeros(3), 1.0), View(depth, mask, K))
    assert res.reliable == (n >= MIN_SUPPORT_PX)
    assert res.score == pytest.approx(min(1.0, n / MIN_SUPPORT_PX))
    assert (res.reason is None) == res.reliable


def test_generated_frames_are_never_refused(tmp_path):
    from posereg.synth import generate_dataset

    generate_dataset(tmp_path / "ds", scenes=2, images_per_scene=3, seed=3, splits=("test",), colour=False)
    assert _refused(BopDataset(tmp_path / "ds"), "test") == []


@pytest.mark.parametrize("root, split", REAL, ids=["ycbv", "lmo"])
def test_real_frames_are_never_refused(root, split):
    if not root.is_dir():
        pytest.skip(f"{root} not available")
    assert _refused(BopDataset(root), split) == []


def _refused(ds: BopDataset, split: str) -> list[tuple[int, int, int, str]]:
    """The GT instances of ``split``'s targets the check refuses: (scene, image, object, why)."""
    out = []
    for t in ds.targets(split):
        cam = ds.scene_camera(split, t.scene_id)[t.im_id]
        depth = ds.depth(split, t.scene_id, t.im_id, cam)
        for g, gt in enumerate(ds.scene_gt(split, t.scene_id)[t.im_id]):
            if gt.obj_id == t.obj_id:
                mask = read_mask(ds.mask_path(split, t.scene_id, t.im_id, g), depth.shape)
                why = implausible(depth, mask, cam.K, ds.models_info[t.obj_id]["diameter"])
                if why is not None:
                    out.append((t.scene_id, t.im_id, t.obj_id, why[1]))
    return out


def test_min_score_flags_a_pose_below_it_and_exits_3(frame, tmp_path, capsys):
    from posereg.bop.detections import rle_encode

    dets = tmp_path / "dets.json"  # the frame's own mask, detected with confidence 0.5
    entry = {"scene_id": 0, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [0, 0, 1, 1]}
    write_json(dets, [{**entry, "segmentation": rle_encode(frame["mask_b"])}])
    base = ["register", str(frame["depth"]), str(dets), str(frame["model"])]
    base += ["--camera", str(frame["dir"] / "camera.json"), "--method", "icp"]
    assert main([*base, "--out", str(tmp_path / "free.json")]) == 0
    score = json.loads((tmp_path / "free.json").read_text())["score"]  # 0.5 × the fit's
    assert 0.0 < score <= 0.5
    for min_score, rc, reliable in ((score - 0.01, 0, True), (score + 0.01, 3, False)):
        pose = tmp_path / f"pose{min_score}.json"
        assert main([*base, "--min-score", f"{min_score:.4f}", "--out", str(pose)]) == rc
        record = json.loads(pose.read_text())
        assert record["score"] == score and record["reliable"] is reliable
        assert reliable or f"below --min-score {float(f'{min_score:.4f}'):g}" in record["reason"]
    capsys.readouterr()
    assert main([*base, "--min-score", "1.5"]) == 2 and "--min-score" in capsys.readouterr().err


def test_bop_export_fails_the_instances_that_lie_and_refuses_a_split_that_does(tmp_path, capsys):
    """A scene_camera.json whose depth_scale is 100× too small: every instance's masked depth is a few mm
    from the lens, so each is a failure saying why, and a run with no row left is one line and exit 2;
    --force registers them anyway. The tiny root as written is never refused (tests/test_cli_export.py)."""

    from test_pipeline import write_tiny_bop

    root = write_tiny_bop(tmp_path / "tiny")
    for cam_file in root.glob("test/*/scene_camera.json"):
        cams = json.loads(cam_file.read_text())
        for c in cams.values():
            c["depth_scale"] *= 0.01
        cam_file.write_text(json.dumps(cams))
    before = _digest([p for p in root.rglob("*") if p.is_file()])
    args = [
        "bop-export",
        "--root",
        str(root),
        "--method",
        "icp",
        "--no-icp",
        "--out",
        str(tmp_path / "r.csv"),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "4 instances fail the plausibility check and none passed" in lines[0]
    assert "--force" in lines[0]
    assert "mm away" in lines[0]
    forced = ["bop-export", "--root", str(root), "--method", "icp", "--no-icp", "--force", "--no-resume"]
    assert main([*forced, "--out", str(tmp_path / "f.csv")]) == 0
    assert "plausibility" not in capsys.readouterr().out
    assert _digest([p for p in root.rglob("*") if p.is_file()]) == before


@pytest.mark.parametrize("n_matches, evidence", [(2, {}), (3, {}), (2, {"fitness": 1.0})])
def test_an_unverified_pose_on_too_few_matches_is_flagged(n_matches, evidence):
    depth, mask = np.full((60, 100), 800.0), np.ones((60, 100), bool)
    res = RegistrationResult(
        np.eye(3), np.zeros(3), 0.9, matches=np.zeros((n_matches, 2), int), evidence=evidence
    )
    res = flag_support(res, View(depth, mask, K))
    few = n_matches < MIN_MATCHES and not evidence  # a verified (+icp) pose stands on its own fit
    assert res.reliable is not few and res.score == (0.0 if few else 0.9)
    assert few == (res.reason is not None and "2 point matches" in res.reason)


def test_track_loses_the_frames_that_lie_and_refuses_a_sequence_that_does(frame, tmp_path, capsys):
    """A sequence folder read with a depth scale 100× too small: each frame is lost saying why, a run with
    no frame left is one line and exit 2; --force registers them anyway."""
    seq = tmp_path / "seq"
    for sub, key in (("depth", "depth"), ("mask", "mask")):
        (seq / sub).mkdir(parents=True)
        (seq / sub / "000000.png").write_bytes(frame[key].read_bytes())
    args = ["track", str(seq), "--model", str(frame["model"]), "--K", KARG, "--depth-scale", "0.001"]
    args += ["--method", "icp", "--no-icp", "--mesh-units", "mm"]
    assert main(args) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no frame was registered" in lines[0] and "--force" in lines[0], lines
    assert "mm away" in lines[0]
    main([*args, "--force"])  # registered (ICP may still find nothing on depth 100× too near: then lost)
    captured = capsys.readouterr()
    assert "mm away" not in captured.out + captured.err and "plausib" not in captured.out + captured.err
