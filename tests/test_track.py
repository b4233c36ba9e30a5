"""posereg.tracking and ``posereg track``: a rendered drill moving through frames, a mask that jumps, a turn
the previous pose cannot follow, determinism, bad inputs and both input forms of the command."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from test_cli_register import KARG, R_GT, T_GT, H, K, W
from test_pipeline import write_tiny_bop

from posereg.bop.images import read_mask, write_depth, write_mask
from posereg.bop.models import write_model_ply
from posereg.bop.types import ObjectModel
from posereg.cli import main
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import axis_angle, diameter_of, rotation_error_deg
from posereg.methods.base import RegistrationMethod
from posereg.methods.registry import make_method
from posereg.synth.objects import make_object
from posereg.tracking import TrackConfig, Tracker, short_method

N_FRAMES = 4
STEP_DEG, STEP_MM = 3.0, np.array([6.0, -3.0, 5.0])  # per frame: the previous pose is ≥ 3° and 8 mm off
# the alignment's optimum lies within the model's surface sampling (SurfaceParams: diameter / 100, 2 mm on
# the 200 mm drill) of the rendered pose; noise-free depth adds nothing
TOL_MM, TOL_DEG = 2.0, 1.0


def _drill() -> ObjectModel:
    mesh = make_object("drill", 200.0, np.random.default_rng(1))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return ObjectModel(1, V, F, diameter_of(V))


MODEL = _drill()


def gt_pose(k: int, turn: float = 0.0, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Frame k's pose: the drill turned STEP_DEG about y and moved STEP_MM per frame; ``turn`` (deg) more
    about y, ``shift`` (mm) more along x."""
    R = R_GT @ axis_angle([0, 1, 0], np.radians(STEP_DEG * k + turn))
    return R, T_GT + STEP_MM * k + np.array([shift, 0.0, 0.0])


def render(poses: list) -> list[tuple[np.ndarray, np.ndarray]]:
    """(depth (H, W) mm, mask (H, W) bool) of the drill at each pose."""
    r = DepthRenderer(K, W, H)
    out = []
    for R, t in poses:
        depth, label = r.render([(MODEL.vertices, MODEL.faces)], [(R, t)])
        out.append((depth, label == 0))
    return out


class Counting(RegistrationMethod):
    """A method that counts its calls and hands them to ``inner``."""

    def __init__(self, inner: RegistrationMethod):
        self.inner, self.calls, self.name = inner, 0, inner.name

    def register(self, model, target, init=None, view=None):
        self.calls += 1
        return self.inner.register(model, target, init, view)


@pytest.fixture(scope="module")
def methods() -> dict[str, RegistrationMethod]:
    """A full search cheaper than the shipped network (ICP from 24 hypotheses, +icp) and the short path,
    built once so the model's preparation is paid once."""
    return {"full": make_method("icp", icp="point", hypotheses=24), "short": short_method()}


@pytest.fixture(scope="module")
def smooth() -> list:
    return render([gt_pose(k) for k in range(N_FRAMES)])


def _close(result, pose) -> tuple[float, float]:
    return rotation_error_deg(result.R, pose[0]), float(np.linalg.norm(result.t - pose[1]))


def test_tracking_a_sequence_finds_each_pose_on_the_short_path(methods, smooth):
    full = Counting(methods["full"])
    tracker = Tracker(MODEL, full, methods["short"])
    steps = [tracker.step(d, m, K) for d, m in smooth]
    assert [s.mode for s in steps] == ["full"] + ["tracked"] * (N_FRAMES - 1)
    assert full.calls == 1  # the full search ran on the first frame only
    for k, s in enumerate(steps):
        deg, mm = _close(s.result, gt_pose(k))
        assert deg < TOL_DEG and mm < TOL_MM, (k, deg, mm)
    prev_deg, prev_mm = _close(steps[1].result, gt_pose(0))  # where frame 1 started: off by more
    assert prev_deg > 2 * TOL_DEG and prev_mm > 2 * TOL_MM


# the two cases a fallback exists for, each decided by one threshold: frame 2's mask jumps 250 mm aside
# (the box overlap), or the drill turns 90° in place, which the short ICP cannot follow (the score)
CASES = {"jump": {"shift": 250.0}, "turn": {"turn": 90.0}}
OFF = {"none": {}, "min_score": {"min_score": 0.0}, "min_overlap": {"min_overlap": 0.0}}
DECIDES = {"jump": ("min_overlap", "moved off the pose"), "turn": ("min_score", "tracked score")}


@pytest.mark.parametrize("off", OFF)
@pytest.mark.parametrize("case", CASES)
def test_a_fallback_is_decided_by_its_own_threshold(methods, smooth, case, off):
    moved = render([gt_pose(2, **CASES[case])])[0]
    tracker = Tracker(MODEL, methods["full"], methods["short"], TrackConfig(**OFF[off]))
    steps = [tracker.step(d, m, K) for d, m in [*smooth[:2], moved]]
    term, reason = DECIDES[case]
    deg, mm = _close(steps[-1].result, gt_pose(2, **CASES[case]))
    if off == term:  # its own threshold off: the case is lost (tracked wrong, or another reason)
        assert steps[-1].mode != "fallback" or reason not in steps[-1].reason
        if case == "turn":
            assert steps[-1].mode == "tracked" and deg > 45.0
    else:
        assert steps[-1].mode == "fallback" and reason in steps[-1].reason, steps[-1].reason
        assert deg < TOL_DEG and mm < TOL_MM  # the full search found it


def test_a_tracker_run_twice_gives_the_same_poses(methods, smooth):
    runs = []
    for _ in range(2):
        tracker = Tracker(MODEL, methods["full"], methods["short"], seed=7)
        runs.append([tracker.step(d, m, K).result.transformation for d, m in smooth[:3]])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


# --- the command ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory, smooth) -> dict[str, Path]:
    """A sequence folder (depth/ in 0.1 mm units, mask/, the frames' numbers as names) and the model."""
    d = tmp_path_factory.mktemp("seq")
    for k, (depth, mask) in enumerate(smooth[:3]):
        write_depth(d / "seq" / "depth" / f"{k:06d}.png", depth, 0.1)
        write_mask(d / "seq" / "mask" / f"{k:06d}.png", mask)
    write_model_ply(d / "obj_000001.ply", MODEL.vertices, MODEL.faces)
    return {"seq": d / "seq", "model": d / "obj_000001.ply"}


def _track_args(f: dict, *extra) -> list[str]:
    base = ["track", f["seq"], "--model", f["model"], "--K", KARG, "--depth-scale", "0.1"]
    return [str(a) for a in [*base, "--method", "icp", "--hypotheses", "24", "--mesh-units", "mm", *extra]]


def test_track_a_folder_writes_json_csv_and_overlays(folder, tmp_path, capsys):
    out, overlay = tmp_path / "track.json", tmp_path / "overlay"
    assert main(_track_args(folder, "--out", out, "--overlay", overlay)) == 0
    text = capsys.readouterr().out
    assert "full" in text and "tracked" in text
    frames = json.loads(out.read_text())["frames"]
    assert [f["mode"] for f in frames] == ["full", "tracked", "tracked"]
    for k, f in enumerate(frames):
        deg = rotation_error_deg(np.array(f["R"]), gt_pose(k)[0])
        assert deg < TOL_DEG and np.linalg.norm(np.array(f["t"]) - gt_pose(k)[1]) < TOL_MM
    assert sorted(p.name for p in overlay.iterdir()) == ["000000.png", "000001.png", "000002.png"]


def test_track_with_a_seed_writes_the_same_csv_rows_twice(folder, tmp_path):
    outs = [tmp_path / "a.csv", tmp_path / "b.csv"]
    for out in outs:
        assert main(_track_args(folder, "--seed", "3", "--out", out)) == 0
    rows = list(csv.DictReader(outs[0].open()))
    assert [(r["scene_id"], r["im_id"], r["obj_id"]) for r in rows] == [("0", str(k), "1") for k in range(3)]
    a, b = ([r[:-1] for r in csv.reader(o.open())] for o in outs)  # all but the time column
    assert a == b


def test_track_through_a_bop_scene_loses_only_the_frames_without_input(tmp_path, capsys):
    root = write_tiny_bop(tmp_path / "tiny")
    out = tmp_path / "r.csv"
    argv = ["track", "--root", root, "--dataset", "tiny", "--split", "test", "--scene", "0", "--obj-id", "1"]
    argv += ["--method", "icp", "--hypotheses", "24", "--out", out]
    assert main([str(a) for a in argv]) == 0
    text = capsys.readouterr().out
    assert "lost" in text  # image 2 has no depth, image 3 no mask of obj 1
    rows = list(csv.DictReader(out.open()))
    assert [(r["scene_id"], r["im_id"]) for r in rows] == [("0", "0"), ("0", "1")]


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda a, f, t: [*a, "--root", t], "not both"),
        (lambda a, f, t: [*a, "--out", t / "x.txt"], "x.txt"),
        (lambda a, f, t: [*a, "--fallback-score", "1.5"], "min_score"),
        (lambda a, f, t: [x if x != str(f["model"]) else str(t / "none.ply") for x in a], "none.ply"),
        (lambda a, f, t: [str(t) if x == str(f["seq"]) else x for x in a], "depth/"),
        (lambda a, f, t: ["track", "--root", f["seq"]], "--scene"),
    ],
    ids=["both-forms", "out-suffix", "score-range", "no-model", "no-depth-folder", "no-scene"],
)
def test_track_bad_inputs_are_one_line(folder, tmp_path, capsys, edit, words):
    argv = edit(_track_args(folder), folder, tmp_path)
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and words in err, err


def test_a_frame_without_its_mask_is_named_before_any_work(folder, tmp_path, capsys):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(folder["seq"], seq)
    (seq / "mask" / "000001.png").unlink()
    assert main(_track_args({**folder, "seq": seq}, "--out", tmp_path / "o.csv")) == 2
    err = capsys.readouterr().err.strip()
    assert "000001.png" in err and "no mask" in err and not (tmp_path / "o.csv").exists()


def test_track_a_folder_of_detections_takes_each_frame_s_best(folder, tmp_path):
    """Each frame's detections/STEM.json holds the drill's mask (score 0.9) and a worse-scored decoy of the
    same object over the empty background: the best detection is the one tracked, its score times the fit."""
    import shutil

    from posereg.bop.detections import rle_encode

    seq = tmp_path / "seq"
    shutil.copytree(folder["seq"] / "depth", seq / "depth")
    decoy = np.zeros((H, W), bool)
    decoy[10:60, 10:60] = True  # no depth there: tracked, it would lose the frame
    for k in range(3):
        mask = read_mask(folder["seq"] / "mask" / f"{k:06d}.png")
        dets = [
            {"scene_id": 0, "image_id": k, "category_id": 1, "score": s, "bbox": [0, 0, 1, 1]}
            | {"segmentation": rle_encode(m)}
            for s, m in ((0.4, decoy), (0.9, mask))
        ]
        (seq / "detections").mkdir(exist_ok=True)
        (seq / "detections" / f"{k:06d}.json").write_text(json.dumps(dets))
    out = tmp_path / "t.json"
    assert main(_track_args({**folder, "seq": seq}, "--out", out)) == 0
    frames = json.loads(out.read_text())["frames"]
    assert [f["mode"] for f in frames] == ["full", "tracked", "tracked"]
    for k, f in enumerate(frames):
        assert rotation_error_deg(np.array(f["R"]), gt_pose(k)[0]) < TOL_DEG
        assert f["score"] <= 0.9  # the detector's 0.9 times the fit's score
