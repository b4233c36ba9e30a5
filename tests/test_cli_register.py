"""``posereg register``: a rendered frame of a known model at a known pose, good runs and every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from posereg.bop.images import read_depth, read_image, read_mask, write_depth, write_mask
from posereg.bop.models import read_model, write_model_ply
from posereg.cli import main
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import axis_angle, euler_zyx, rotation_error_deg
from posereg.synth.objects import make_object

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480
R_GT = euler_zyx(2.0, 1.0, -2.5)
T_GT = np.array([30.0, -20.0, 700.0])
KARG = "572.4114,573.57043,325.2611,242.04899"


def drill_view() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The test drill (vertices, faces, mm) rendered at (R_GT, T_GT): depth (H, W) mm and labels (H, W)."""
    mesh = make_object("drill", 200.0, np.random.default_rng(1))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return V, F, *DepthRenderer(K, W, H).render([(V, F)], [(R_GT, T_GT)])


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> dict[str, Path]:
    """depth (0.1 mm units), mask, model, camera JSON and RGB of one rendered drill."""
    d = tmp_path_factory.mktemp("frame")
    V, F, depth, label = drill_view()
    files = {
        "depth": d / "depth.png",
        "mask": d / "mask.png",
        "model": d / "obj_000001.ply",
        "camera": d / "scene_camera.json",
        "rgb": d / "rgb.png",
    }
    write_depth(files["depth"], depth, 0.1)
    write_mask(files["mask"], label == 0)
    write_model_ply(files["model"], V, F)
    write_json(files["camera"], {"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}})
    from posereg.viz import write_png

    write_png(files["rgb"], np.full((H, W, 3), 90, np.uint8))
    return files


def run(args: list) -> int:
    return main([str(a) for a in args])


def base_args(f: dict[str, Path]) -> list:
    return ["register", f["depth"], f["mask"], f["model"]]


def camera_args(f: dict[str, Path]) -> list:
    """base_args with the intrinsics and depth scale given on the command line."""
    return [*base_args(f), "--K", KARG, "--depth-scale", 0.1]


def test_ransac_icp_from_no_init_recovers_the_pose(frame, tmp_path, capsys):
    out, overlay = tmp_path / "pose.json", tmp_path / "overlay.png"
    rc = run(
        [*base_args(frame), "--camera", f"{frame['camera']}:0", "--method", "ransac", "--icp"]
        + ["--out", out, "--overlay", overlay, "--rgb", frame["rgb"]]
    )
    text = capsys.readouterr().out
    assert rc == 0
    assert "ransac+icp" in text and "score" in text and "matches" in text and "icp" in text
    pose = json.loads(out.read_text())
    R, t = np.array(pose["R"]), np.array(pose["t"])
    assert rotation_error_deg(R, R_GT) < 2.0 and np.linalg.norm(t - T_GT) < 5.0
    assert np.allclose(np.array(pose["cam_R_m2c"]).reshape(3, 3), R) and pose["n_matches"] > 0
    assert {"cloud", "features", "register", "icp", "other"} == set(pose["timings_s"])  # other: call's rest
    img = read_image(overlay)
    assert img.shape == (H, W, 3)
    mask = read_mask(frame["mask"])
    g = img.astype(int)
    green = (g[..., 1] - g[..., 0] > 40) & (g[..., 1] - g[..., 2] > 40)  # tint + outline over the grey
    assert green[mask].mean() > 0.5 and green[~mask].mean() < 0.01  # drawn where the object is


def test_icp_from_a_near_init_recovers_the_pose(frame, tmp_path, capsys):
    init = tmp_path / "init.json"
    R0 = axis_angle([1.0, 1.0, 0.3], np.radians(10.0)) @ R_GT
    write_json(init, {"R": R0.tolist(), "t": (T_GT + [8.0, -6.0, 5.0]).tolist()})
    out = tmp_path / "pose.json"
    rc = run(
        [
            *camera_args(frame),
            "--method",
            "icp",
            "--init",
            init,
            "--out",
            out,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    pose = json.loads(out.read_text())
    assert rotation_error_deg(np.array(pose["R"]), R_GT) < 2.0 and np.linalg.norm(pose["t"] - T_GT) < 5.0


def test_overlay_on_coloured_depth_without_rgb(frame, tmp_path):
    init = tmp_path / "init.json"
    write_json(init, {"cam_R_m2c": R_GT.ravel().tolist(), "cam_t_m2c": T_GT.tolist()})
    overlay = tmp_path / "o.png"
    assert (
        run(
            [
                *base_args(frame),
                "--camera",
                frame["camera"],
                "--method",
                "icp",
                "--init",
                init,
                "--overlay",
                overlay,
            ]
        )
        == 0
    )
    img = read_image(overlay)
    assert img.shape == (H, W, 3) and img.std() > 10  # depth colours, not a blank image


def _bad_depth_8bit(d: Path, f: dict) -> list:
    p = d / "depth8.png"
    write_mask(p, read_mask(f["mask"]))  # an 8-bit image
    return ["register", p, f["mask"], f["model"], "--K", KARG], p


def _bad_missing(d: Path, f: dict) -> list:
    p = d / "nope.png"
    return ["register", p, f["mask"], f["model"], "--K", KARG], p


def _bad_unreadable(d: Path, f: dict) -> list:
    p = d / "garbage.png"
    p.write_bytes(b"not a png at all")
    return ["register", p, f["mask"], f["model"], "--K", KARG], p


def _bad_mask_size(d: Path, f: dict) -> list:
    p = d / "small_mask.png"
    write_mask(p, np.ones((240, 320), bool))
    return ["register", f["depth"], p, f["model"], "--K", KARG], p


def _bad_mask_empty(d: Path, f: dict) -> list:
    p = d / "empty_mask.png"
    write_mask(p, np.zeros((H, W), bool))
    return ["register", f["depth"], p, f["model"], "--K", KARG], p


def _bad_mask_few_pixels(d: Path, f: dict) -> list:
    p = d / "few_mask.png"
    m = np.zeros((H, W), bool)
    m[0, :5] = True  # image corner: no depth there
    v, u = np.nonzero(read_mask(f["mask"]))
    m[v[:3], u[:3]] = True  # three pixels on the object
    write_mask(p, m)
    return ["register", f["depth"], p, f["model"], "--K", KARG, "--method", "icp"], p


def _bad_K(d: Path, f: dict) -> list:
    return ["register", f["depth"], f["mask"], f["model"], "--K", "0,573.5,325.2,242.0"], "--K"


def _bad_model_no_faces(d: Path, f: dict) -> list:
    p = d / "points.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    return ["register", f["depth"], f["mask"], p, "--K", KARG], p


def _bad_checkpoint(d: Path, f: dict) -> list:
    p = d / "run" / "best.pt"
    return [
        "register",
        f["depth"],
        f["mask"],
        f["model"],
        "--K",
        KARG,
        "--method",
        "dcp-mn",
        "--checkpoint",
        p,
    ], p


BAD = {
    "missing depth PNG": (_bad_missing, "image not found"),
    "unreadable depth PNG": (_bad_unreadable, "unreadable image"),
    "8-bit depth": (_bad_depth_8bit, "16-bit"),
    "mask of another size": (_bad_mask_size, "mask is 320x240, depth is 640x480"),
    "empty mask": (_bad_mask_empty, "mask is empty"),
    "mask with < 10 valid depth pixels": (_bad_mask_few_pixels, "only 3 valid depth pixels"),
    "zero focal length": (_bad_K, "focal length must be positive"),
    "model with no faces": (_bad_model_no_faces, "no faces"),
    "checkpoint missing": (_bad_checkpoint, "checkpoint not found"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_naming_the_file_and_exit_2(case, frame, tmp_path, capsys):
    make, problem = BAD[case]
    args, culprit = make(tmp_path, frame)
    rc = run(args)
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert rc == 2, captured
    assert len(lines) == 1, lines
    assert str(culprit) in lines[0] and problem in lines[0], lines[0]
    assert "Traceback" not in captured.err + captured.out


def test_camera_file_with_several_images_needs_an_id(frame, tmp_path, capsys):
    cam = tmp_path / "cams.json"
    entry = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
    write_json(cam, {"0": entry, "5": entry})
    assert run([*base_args(frame), "--camera", cam, "--method", "icp"]) == 2
    assert f"{cam}:IM_ID" in capsys.readouterr().err
    assert run([*base_args(frame), "--camera", f"{cam}:7", "--method", "icp"]) == 2
    assert "no image 7" in capsys.readouterr().err


def test_learned_method_runs_from_a_checkpoint(frame, tmp_path, capsys):
    pytest.importorskip("posereg.methods.learned")
    import torch

    from posereg.networks.build import build_model
    from posereg.networks.config import NetworkConfig
    from posereg.training.checkpoint import save_checkpoint

    torch.manual_seed(0)
    config = NetworkConfig(
        n_source=256, n_target=192, k=8, widths=(16, 16, 32, 64), emb_dims=64, heads=4, ff_dims=64
    )
    ckpt = tmp_path / "best.pt"
    save_checkpoint(ckpt, build_model(config), config)
    out = tmp_path / "pose.json"
    rc = run(
        [
            *camera_args(frame),
            "--method",
            "dcp-mn",
            "--checkpoint",
            ckpt,
            "--icp",
            "--out",
            out,
        ]
    )
    assert rc == 0
    pose = json.loads(out.read_text())
    R = np.array(pose["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert "icp" in pose["timings_s"] and pose["method"] == "dcp-mn+icp"
    # the wrong network type is refused, naming the checkpoint
    assert run([*base_args(frame), "--K", KARG, "--method", "idam-mn", "--checkpoint", ckpt]) == 2
    # precision and threads are learned-method options: bad values exit 2 with one line
    for extra, problem in ((["--precision", "half"], "precision"), (["--threads", "0"], "threads")):
        args = [*base_args(frame), "--K", KARG, "--method", "dcp-mn", "--checkpoint", ckpt, *extra]
        assert run(args) == 2
        assert problem in capsys.readouterr().err
    assert run([*base_args(frame), "--K", KARG, "--method", "icp", "--precision", "fp32"]) == 2
    assert "only to learned methods" in capsys.readouterr().err


def test_a_detections_json_stands_for_the_mask(frame, tmp_path, capsys):
    from posereg.bop.detections import rle_encode

    mask = read_mask(frame["mask"])
    init = tmp_path / "init.json"
    R0, t0 = axis_angle(np.array([1.0, -0.5, 0.3]), np.radians(6.0)) @ R_GT, T_GT + np.array([6.0, -4.0, 8.0])
    write_json(init, {"R": R0.tolist(), "t": t0.tolist()})  # off the GT: ICP has to find it
    empty = np.zeros_like(mask)
    dets = tmp_path / "dets.json"
    entry = {"scene_id": 0, "image_id": 0, "category_id": 1, "bbox": [0, 0, 1, 1], "time": 0.1}
    write_json(
        dets,
        [
            {**entry, "score": 0.5, "segmentation": rle_encode(empty)},
            {**entry, "score": 0.8, "segmentation": rle_encode(mask)},
        ],
    )
    common = ["--K", KARG, "--depth-scale", 0.1, "--method", "icp", "--no-icp", "--init", init]
    out_png, out_det = tmp_path / "png.json", tmp_path / "det.json"
    assert run([*base_args(frame), *common, "--out", out_png]) == 0
    args = ["register", frame["depth"], dets, frame["model"], *common, "--detection-index", 1]
    assert run([*args, "--out", out_det]) == 0
    a, b = json.loads(out_png.read_text()), json.loads(out_det.read_text())
    np.testing.assert_allclose(b["R"], a["R"])
    np.testing.assert_allclose(b["t"], a["t"])
    for pose in (a, b):  # the same mask's cloud, so the same pose, and that pose is the GT
        assert rotation_error_deg(np.array(pose["R"]), R_GT) < 1.0
        assert np.linalg.norm(np.array(pose["t"]) - T_GT) < 2.0
    assert b["score"] == pytest.approx(0.8 * a["score"])  # the detector's confidence times the fit's
    capsys.readouterr()
    for extra, problem in (
        ([], "holds 2 detections"),
        (["--detection-index", 5], "out of range"),
        (["--detection-index", 0], "mask is empty"),
    ):
        assert run(["register", frame["depth"], dets, frame["model"], *common, *extra]) == 2
        err = capsys.readouterr().err
        assert problem in err and str(dets) in err and len(err.strip().splitlines()) == 1
    other = tmp_path / "other.json"  # a detection of object 2, and one of image 7
    write_json(
        other,
        [
            {**entry, "category_id": 2, "score": 0.8, "segmentation": rle_encode(mask)},
            {**entry, "image_id": 7, "score": 0.8, "segmentation": rle_encode(mask)},
        ],
    )
    cam = ["--camera", f"{frame['camera']}:0", "--method", "icp", "--no-icp", "--init", init]
    for index, problem in ((0, "is of object 2, the model obj_000001.ply is object 1"), (1, "is in image 7")):
        assert run(["register", frame["depth"], other, frame["model"], *cam, "--detection-index", index]) == 2
        err = capsys.readouterr().err
        assert problem in err and str(other) in err and len(err.strip().splitlines()) == 1


def test_save_ply_writes_the_masked_cloud_and_the_posed_model_and_the_json_has_a_quaternion(frame, tmp_path):
    import trimesh

    from posereg.geometry.clouds import backproject
    from posereg.geometry.transforms import axis_angle

    out, plys = tmp_path / "pose.json", tmp_path / "plys"
    args = [*base_args(frame), "--K", KARG, "--depth-scale", 0.1, "--method", "icp", "--out", out]
    assert run([*args, "--save-ply", plys]) == 0
    pose = json.loads(out.read_text())
    R, t = np.array(pose["R"]), np.array(pose["t"])
    depth = read_depth(frame["depth"], 0.1)
    target = trimesh.load(plys / "target.ply")
    np.testing.assert_allclose(target.vertices, backproject(depth, read_mask(frame["mask"]), K), atol=1e-4)
    model = read_model(frame["model"], 1)
    posed = trimesh.load(plys / "model.ply", process=False)
    np.testing.assert_allclose(posed.vertices, model.vertices @ R.T + t, atol=1e-3)  # float32 PLY
    w, x, y, z = pose["q_wxyz"]
    angle, axis = 2 * np.arccos(np.clip(w, -1, 1)), np.array([x, y, z])
    rebuilt = axis_angle(axis / max(np.linalg.norm(axis), 1e-12), angle)
    np.testing.assert_allclose(rebuilt, R, atol=1e-6)
    assert w >= 0 and np.linalg.norm(pose["q_wxyz"]) == pytest.approx(1.0)
