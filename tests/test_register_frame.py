"""``register`` on every instance of a frame in one call (issue 35, part 2): the multi call gives the single
calls' poses, from mask files, a label image or detections, with --models or --model; one JSON list, BOP CSV
rows, an overlay and PLYs per instance; every bad input is one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from posereg.bop.detections import rle_encode
from posereg.bop.images import read_depth, read_image, read_mask, write_depth, write_mask
from posereg.bop.models import read_model, write_model_ply
from posereg.cli import main
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import axis_angle, diameter_of, rotation_error_deg
from posereg.synth.objects import make_object

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480
KARG = "572.4114,573.57043,325.2611,242.04899"
# two objects side by side, each turned 12° off the camera's axes (ICP from its start converges there)
POSES = {
    1: (
        "drill",
        180.0,
        axis_angle(np.array([1.0, 0.4, 0.2]), np.radians(12.0)),
        np.array([-110.0, 10.0, 750.0]),
    ),
    2: (
        "jug",
        150.0,
        axis_angle(np.array([-0.3, 1.0, 0.5]), np.radians(12.0)),
        np.array([120.0, -15.0, 700.0]),
    ),
}
LABELS = {1: 3, 2: 7}  # obj_id → its value in the label image
FAST = ["--method", "dcp-mn", "--hypotheses", "1", "--no-icp"]  # the batched network, one pass
ICP = ["--method", "icp", "--no-icp"]  # ICP from its start: lands on the GT here


def run(args: list) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict[str, Path]:
    """A rendered frame of two objects: depth (0.1 mm), a mask each, a label image and its map, a models
    folder (obj_000001/2.ply, models_info.json) and a detections JSON (the two masks and an empty one)."""
    d = tmp_path_factory.mktemp("scene")
    meshes = {o: make_object(kind, size, np.random.default_rng(o)) for o, (kind, size, _, _) in POSES.items()}
    depth, label = DepthRenderer(K, W, H).render(
        [(np.asarray(m.vertices), np.asarray(m.faces)) for m in meshes.values()],
        [(R, t) for _, _, R, t in POSES.values()],
    )
    files = {
        "depth": d / "depth.png",
        "models": d / "models",
        "labels": d / "labels.png",
        "map": d / "map.json",
    }
    write_depth(files["depth"], depth, 0.1)
    info, labels = {}, np.zeros((H, W), np.uint8)
    for i, (o, m) in enumerate(meshes.items()):
        write_model_ply(files["models"] / f"obj_{o:06d}.ply", np.asarray(m.vertices), np.asarray(m.faces))
        info[str(o)] = {"diameter": diameter_of(np.asarray(m.vertices))}
        files[f"mask{o}"] = d / f"mask{o}.png"
        write_mask(files[f"mask{o}"], label == i)
        labels[label == i] = LABELS[o]
    write_json(files["models"] / "models_info.json", info)
    write_mask(d / "unused.png", labels > 0)
    import cv2

    cv2.imwrite(str(files["labels"]), labels)
    write_json(files["map"], {str(v): o for o, v in LABELS.items()})
    files["dets"] = d / "dets.json"
    entry = {"scene_id": 2, "image_id": 3, "bbox": [0, 0, 1, 1], "time": 0.1}
    write_json(
        files["dets"],
        [
            {**entry, "category_id": 2, "score": 0.5, "segmentation": rle_encode(label == 1)},
            {**entry, "category_id": 1, "score": 0.2, "segmentation": rle_encode(label == 0)},  # below 0.3
            {**entry, "category_id": 1, "score": 0.8, "segmentation": rle_encode(label == 0)},
        ],
    )
    return files


def model(s: dict, o: int) -> Path:
    return s["models"] / f"obj_{o:06d}.ply"


def single(s: dict, tmp: Path, o: int, method: list) -> tuple[dict, list[str]]:
    """One ``register DEPTH MASK MODEL`` call on instance ``o``: its JSON and its CSV rows."""
    out, csv = tmp / f"single{o}.json", tmp / f"single{o}.csv"
    args = ["register", s["depth"], s[f"mask{o}"], model(s, o), "--K", KARG, "--depth-scale", 0.1, *method]
    assert run([*args, "--out", out, "--csv", csv, "--scene-id", 2, "--im-id", 3]) == 0
    return json.loads(out.read_text()), csv.read_text().splitlines()[1:]


def multi(s: dict, tmp: Path, how: list, method: list, *extra, rc: int = 0) -> list[dict]:
    out = tmp / "multi.json"
    args = ["register", s["depth"], *how, "--K", KARG, "--depth-scale", 0.1, *method, "--out", out, *extra]
    assert run(args) == rc
    return json.loads(out.read_text())


def masks_with_ids(s: dict) -> list:
    return ["--mask", f"{s['mask1']}:1", "--mask", f"{s['mask2']}:2", "--models", s["models"]]


def _no_time(rows: list[str]) -> list[str]:
    return [r.rsplit(",", 1)[0] for r in rows]


@pytest.mark.parametrize("method", [FAST, ICP], ids=["dcp-mn batched", "icp"])
def test_the_multi_call_gives_the_single_calls_poses_and_csv_rows(scene, tmp_path, method):
    ones = [single(scene, tmp_path, o, method) for o in POSES]
    csv = tmp_path / "multi.csv"
    many = multi(scene, tmp_path, masks_with_ids(scene), method, "--csv", csv, "--scene-id", 2, "--im-id", 3)
    assert [r["obj_id"] for r in many] == [1, 2]
    for (one, _), rec in zip(ones, many, strict=True):  # the same cloud and the same network pass: bit-equal
        assert rec["R"] == one["R"] and rec["t"] == one["t"] and rec["score"] == one["score"]
        assert rec["instance"] == one["mask"] and rec["mask"] == one["mask"]
        assert {k: v for k, v in rec.items() if k not in ("obj_id", "instance", "timings_s")} == {
            k: v for k, v in one.items() if k != "timings_s"
        }
    rows = csv.read_text().splitlines()[1:]
    assert _no_time(rows) == _no_time([r for _, one_rows in ones for r in one_rows])
    assert len({r.rsplit(",", 1)[1] for r in rows}) == 1  # BOP: one time per image, on all its rows
    if method is ICP:  # and the poses are the GT's: each mask went with its own model
        for rec, (o, (_, _, R, t)) in zip(many, POSES.items(), strict=True):
            assert rec["obj_id"] == o
            assert rotation_error_deg(np.array(rec["R"]), R) < 1.0 and np.linalg.norm(rec["t"] - t) < 2.0


def _sources(s: dict) -> dict[str, list]:
    return {
        "--labels with --label-map and --models": [
            "--labels",
            s["labels"],
            "--label-map",
            s["map"],
            "--models",
            s["models"],
        ],
        "--mask with one --model each": [
            "--mask",
            s["mask1"],
            "--mask",
            s["mask2"],
            "--model",
            model(s, 1),
            "--model",
            model(s, 2),
        ],
        "--detections with --models": [
            "--detections",
            s["dets"],
            "--models",
            s["models"],
            "--min-score",
            0.3,
        ],
    }


@pytest.mark.parametrize(
    "source",
    ["--labels with --label-map and --models", "--mask with one --model each", "--detections with --models"],
)
def test_each_mask_source_gives_the_same_instances(scene, tmp_path, source):
    ref = {r["obj_id"]: r for r in multi(scene, tmp_path, masks_with_ids(scene), ICP)}
    got = multi(scene, tmp_path, _sources(scene)[source], ICP)
    by_obj = {r["obj_id"]: r for r in got}
    assert len(got) == 2 and set(by_obj) == {1, 2}  # the 0.2 detection is below --min-score 0.3: dropped
    for o, r in by_obj.items():
        assert r["R"] == ref[o]["R"] and r["t"] == ref[o]["t"]
    if source.startswith("--detections"):  # in file order, scored detector × fit
        assert [r["obj_id"] for r in got] == [2, 1]
        assert [r["instance"] for r in got] == [f"{scene['dets']}: detection {k}" for k in (0, 2)]
        assert by_obj[2]["score"] == pytest.approx(0.5 * ref[2]["score"], rel=1e-12)
        assert by_obj[1]["score"] == pytest.approx(0.8 * ref[1]["score"], rel=1e-12)
    if source.startswith("--labels"):
        assert [r["instance"] for r in got] == [f"{scene['labels']}: label {v}" for v in (3, 7)]


def test_one_model_for_every_label_and_the_model_s_own_detections(scene, tmp_path):
    """--model obj_000001.ply with detections: only object 1's; with labels: every label is that object."""
    got = multi(scene, tmp_path, ["--detections", scene["dets"], "--model", model(scene, 1)], ICP)
    assert [r["instance"].rsplit(" ", 1)[1] for r in got] == ["1", "2"] and {r["obj_id"] for r in got} == {1}
    got = multi(scene, tmp_path, ["--labels", scene["labels"], "--model", model(scene, 1)], ICP)
    assert [r["obj_id"] for r in got] == [1, 1]


def test_an_instance_that_fails_is_a_record_and_exit_3_the_others_keep_their_poses(scene, tmp_path, capsys):
    everything = tmp_path / "all.png"
    write_mask(everything, np.ones((H, W), bool))  # an inverted mask: the plausibility check refuses it
    how = [*masks_with_ids(scene), "--mask", f"{everything}:2"]
    got = multi(scene, tmp_path, how, ICP, rc=3)
    assert [("error" in r) for r in got] == [False, False, True]
    assert "the mask covers" in got[2]["error"] and got[2]["reliable"] is False and "R" not in got[2]
    ref = multi(scene, tmp_path, masks_with_ids(scene), ICP)
    assert [r["t"] for r in got[:2]] == [r["t"] for r in ref]
    assert "warning" in capsys.readouterr().err
    forced = multi(scene, tmp_path, how, ICP, "--force")
    assert "error" not in forced[2] and "the mask covers" in forced[2]["warnings"][0]


def _px(R: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The pixel (u, v) of model point p (3,) mm at pose (R, t)."""
    x = K @ (R @ p + t)
    return np.round(x[:2] / x[2]).astype(int)


def test_overlay_draws_each_instance_outline_box_and_axes(scene, tmp_path):
    from posereg.viz import AXIS_RGB, PALETTE, write_png

    overlay, grey = tmp_path / "o.png", tmp_path / "grey.png"
    write_png(grey, np.full((H, W, 3), 90, np.uint8))
    recs = multi(scene, tmp_path, masks_with_ids(scene), ICP, "--overlay", overlay, "--rgb", grey)
    img = read_image(overlay).astype(int)  # (H, W, 3)
    for i, rec in enumerate(recs):
        o = rec["obj_id"]
        mesh = read_model(model(scene, o), o)
        R, t = np.array(rec["R"]), np.array(rec["t"])
        tint = np.all(img == (0.6 * 90 + 0.4 * np.array(PALETTE[i])).astype(np.uint8), axis=2)  # (H, W)
        # the silhouette's fill, but for its outline, box and axis lines; none over the other instance
        assert tint[read_mask(scene[f"mask{o}"])].mean() > 0.6
        assert tint[read_mask(scene[f"mask{3 - o}"])].mean() == 0.0

        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        for corner in (lo, hi, np.array([lo[0], hi[1], lo[2]])):  # box corners: the instance's colour near
            u, v = _px(R, t, corner)
            near = img[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3)
            assert np.abs(near - PALETTE[i]).sum(1).min() < 40, (i, corner)
        for k in range(3):  # each axis halfway along: its colour
            u, v = _px(R, t, 0.25 * mesh.diameter * np.eye(3)[k])
            near = img[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3)
            assert np.abs(near - AXIS_RGB[k]).sum(1).min() < 40, (i, k)


def test_save_ply_writes_each_instance_s_cloud_and_posed_model(scene, tmp_path):
    from posereg.geometry.clouds import backproject

    plys = tmp_path / "plys"
    recs = multi(scene, tmp_path, masks_with_ids(scene), ICP, "--save-ply", plys)
    depth = read_depth(scene["depth"], 0.1)
    for i, rec in enumerate(recs):
        o = rec["obj_id"]
        stem = plys / f"{i:02d}_obj_{o:06d}_"
        target = trimesh.load(f"{stem}target.ply")
        np.testing.assert_allclose(
            target.vertices, backproject(depth, read_mask(scene[f"mask{o}"]), K), atol=1e-4
        )
        posed = trimesh.load(f"{stem}model.ply", process=False)
        V = read_model(model(scene, o), o).vertices
        np.testing.assert_allclose(
            posed.vertices, V @ np.array(rec["R"]).T + rec["t"], atol=1e-3
        )  # float32 PLY
    assert sorted(p.name for p in plys.iterdir()) == sorted(
        f"{i:02d}_obj_{o:06d}_{k}.ply" for i, o in enumerate(POSES) for k in ("model", "target")
    )


def _bad(s: dict, d: Path) -> dict[str, tuple[list, object, str]]:
    """case → (the arguments after DEPTH, the file the line must name, what it must say)."""
    small = d / "small.png"
    write_mask(small, np.ones((240, 320), bool))
    partial = d / "partial.json"
    write_json(partial, {"3": 1})
    other = d / "other.json"
    entry = {"scene_id": 2, "image_id": 3, "bbox": [0, 0, 1, 1], "score": 0.9}
    mask = read_mask(s["mask1"])
    write_json(other, [{**entry, "category_id": 99, "segmentation": rle_encode(mask)}])
    two = d / "two.json"
    write_json(
        two, [{**entry, "category_id": 1, "image_id": k, "segmentation": rle_encode(mask)} for k in (3, 4)]
    )
    info = s["models"] / "models_info.json"
    models = ["--models", s["models"]]
    return {
        "label value with no map entry": (
            ["--labels", s["labels"], "--label-map", partial, *models],
            partial,
            "has no entry for label 7",
        ),
        "detection of an unknown object": (["--detections", other, *models], info, "has no object 99"),
        "mask of another size": (
            ["--mask", f"{small}:1", *models],
            small,
            "mask is 320x240, depth is 640x480",
        ),
        "labels of another size": (["--labels", small, "--model", model(s, 1)], small, "labels are 320x240"),
        "detections of two images": (["--detections", two, *models], two, "detections of 2 images"),
        "a mask with no object id": (["--mask", s["mask1"], *models], s["mask1"], "names no object"),
        "two models for three masks": (
            [
                "--mask",
                s["mask1"],
                "--mask",
                s["mask2"],
                "--mask",
                s["mask1"],
                "--model",
                model(s, 1),
                "--model",
                model(s, 2),
            ],
            "",
            "2 models for 3 masks",
        ),
        "--init with two instances": (
            [*masks_with_ids(s), "--init", partial],
            partial,
            "the frame has 2 instances",
        ),
        "--csv without an object id": (
            ["--mask", s["mask1"], "--model", s["mask1"].parent / "m.ply", "--csv", d / "r.csv"],
            "--csv",
            "the object id of",
        ),
    }


BAD = [
    "label value with no map entry",
    "detection of an unknown object",
    "mask of another size",
    "labels of another size",
    "detections of two images",
    "a mask with no object id",
    "two models for three masks",
    "--init with two instances",
    "--csv without an object id",
]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_naming_the_file_and_exit_2(scene, tmp_path, capsys, case):
    m = scene["mask1"].parent / "m.ply"
    if not m.is_file():
        write_model_ply(m, read_model(model(scene, 1), 1).vertices, read_model(model(scene, 1), 1).faces)
    how, culprit, problem = _bad(scene, tmp_path)[case]
    rc = run(["register", scene["depth"], *how, "--K", KARG, "--depth-scale", 0.1, *ICP])
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert rc == 2, cap
    assert "\n" not in err and "Traceback" not in err + cap.out, err
    assert str(culprit) in err and problem in err, err


LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-real" / "lmo"


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo-real")
def test_lmo_frame_multi_call_equals_eight_single_calls(tmp_path):
    """The shared LM-O frame's eight GT masks in one call: the eight single calls' poses and CSV rows (the
    shipped network, all eight pairs in one pass; bench.frame_register times the full default pipeline)."""
    from bench.frame_register import frame_inputs

    frame, masks, models = frame_inputs(LMO)
    method = FAST
    ones, rows = [], []
    for i, (m, o) in enumerate(masks):
        out, csv = tmp_path / f"{i}.json", tmp_path / f"{i}.csv"
        assert (
            run(
                [
                    "register",
                    frame[0],
                    m,
                    models / f"obj_{o:06d}.ply",
                    *frame[1:],
                    *method,
                    "--out",
                    out,
                    "--csv",
                    csv,
                ]
            )
            == 0
        )
        ones.append(json.loads(out.read_text()))
        rows += csv.read_text().splitlines()[1:]
    out, csv = tmp_path / "multi.json", tmp_path / "multi.csv"
    how = [x for m, o in masks for x in ("--mask", f"{m}:{o}")]
    assert (
        run(["register", frame[0], *how, "--models", models, *frame[1:], *method, "--out", out, "--csv", csv])
        == 0
    )
    many = json.loads(out.read_text())
    assert [r["obj_id"] for r in many] == [o for _, o in masks] == [1, 5, 6, 8, 9, 10, 11, 12]
    for one, rec in zip(ones, many, strict=True):
        assert rec["R"] == one["R"] and rec["t"] == one["t"] and rec["score"] == one["score"]
    assert _no_time(csv.read_text().splitlines()[1:]) == _no_time(rows)
    assert all(r.startswith("2,3,") for r in rows)  # scene 2 image 3, from --camera FILE:3 in 000002/


def test_the_library_registers_the_frame_in_one_batch_with_estimate_pose_s_poses(scene):
    from posereg.frame import FrameInstance, register_frame
    from posereg.methods.registry import make_method
    from posereg.pipeline import estimate_pose

    depth = read_depth(scene["depth"], 0.1)
    method = make_method("icp")
    calls = []
    batch = method.register_batch
    method.register_batch = lambda *a, **k: calls.append(len(a[0])) or batch(*a, **k)  # type: ignore[method-assign]
    objs = {o: read_model(model(scene, o), o) for o in POSES}
    masks = {o: read_mask(scene[f"mask{o}"]) for o in POSES}
    done = register_frame(depth, K, [FrameInstance(masks[o], objs[o], f"m{o}", o) for o in POSES], method)
    assert calls == [2]  # one call for the frame's two instances
    for r, o in zip(done, POSES, strict=True):
        one = estimate_pose(depth, masks[o], K, objs[o], method)
        np.testing.assert_array_equal(r.result.R, one.R)
        np.testing.assert_array_equal(r.result.t, one.t)
        assert r.result.score == one.score and r.error is None


def test_the_positional_mask_or_detections_with_the_new_object_options(scene, tmp_path):
    """``register DEPTH MASK --model FILE`` and ``register DEPTH DETS.json --models DIR``: MASK is one --mask,
    or the --detections; ``register DEPTH MODEL --detections FILE``: the one positional is the model."""
    ref = multi(scene, tmp_path, masks_with_ids(scene), ICP)
    got = multi(scene, tmp_path, [scene["mask1"], "--model", model(scene, 1)], ICP)
    assert [(r["obj_id"], r["t"]) for r in got] == [(1, ref[0]["t"])]
    got = multi(scene, tmp_path, [scene["dets"], "--models", scene["models"], "--min-score", 0.3], ICP)
    assert [(r["obj_id"], r["t"]) for r in got] == [(2, ref[1]["t"]), (1, ref[0]["t"])]
    got = multi(scene, tmp_path, [model(scene, 2), "--detections", scene["dets"]], ICP)
    assert [(r["obj_id"], r["t"]) for r in got] == [(2, ref[1]["t"])]
