"""``register`` reads the files cameras and CAD tools write (issue 35, part 4): float depth (TIFF, NPY) in m
or mm, meshes as OBJ / STL / GLB in m, cm or mm, ROS and RealSense camera files, and writes t in mm or m. Each
format gives what the 16-bit PNG, the PLY in mm and --K give; each bad case is one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from test_cli_register import KARG, R_GT, T_GT, H, K, W, frame  # noqa: F401 (frame: the fixture)

from posereg.bop import io
from posereg.bop.images import read_depth, read_depth_file, write_mask
from posereg.bop.models import read_model, resolve_mesh_units
from posereg.bop.types import ObjectModel
from posereg.cameras import read_camera
from posereg.cli import main
from posereg.fsutil import write_json
from posereg.geometry.transforms import axis_angle
from posereg.units import MM_PER

# float32 metres hold a 700 mm depth to 2^-24 relative (4e-5 mm); the PNG's 0.1 mm steps are exact in it
DEPTH_TOL_MM = 1e-4
# the same cloud and model to that rounding: ICP lands on the same pose (to its own float noise)
POSE_TOL_MM, POSE_TOL_R = 1e-3, 1e-6


def _run(args: list) -> int:
    return main([str(a) for a in args])


def _one_line_exit_2(args: list, capsys, *words: str) -> str:
    rc = _run(args)
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert rc == 2, cap
    assert "\n" not in err and "Traceback" not in err + cap.out, err
    for w in words:
        assert w in err, err
    return err


@pytest.fixture(scope="module")
def fr(frame) -> dict[str, Path]:  # noqa: F811 (the imported fixture)
    """test_cli_register's rendered drill: depth PNG (0.1 mm units), mask, PLY (mm), scene_camera.json."""
    return frame


@pytest.fixture(scope="module")
def init(tmp_path_factory) -> Path:
    """A pose 8° and ~10 mm off the GT: ICP has to move it."""
    p = tmp_path_factory.mktemp("init") / "init.json"
    R0 = axis_angle(np.array([1.0, -0.5, 0.3]), np.radians(8.0)) @ R_GT
    write_json(p, {"R": R0.tolist(), "t": (T_GT + [6.0, -4.0, 8.0]).tolist()})
    return p


def _pose(fr, tmp_path, init, depth=None, model=None, camera=("--K", KARG), *extra) -> dict:
    out = tmp_path / f"pose{len(list(tmp_path.glob('pose*.json')))}.json"
    args = ["register", depth or fr["depth"], fr["mask"], model or fr["model"], *camera]
    args += ["--method", "icp", "--no-icp", "--init", init, "--out", out, *extra]
    if depth is None and "--depth-scale" not in extra:
        args += ["--depth-scale", 0.1]
    assert _run(args) == 0
    return json.loads(out.read_text())


def _same_pose(a: dict, b: dict) -> None:
    np.testing.assert_allclose(np.array(a["R"]), np.array(b["R"]), atol=POSE_TOL_R)
    np.testing.assert_allclose(np.array(a["t"]), np.array(b["t"]), atol=POSE_TOL_MM)


@pytest.fixture(scope="module")
def reference(fr, init, tmp_path_factory) -> dict:
    """The pose from the 16-bit PNG (0.1 mm units), the PLY in mm and --K."""
    return _pose(fr, tmp_path_factory.mktemp("ref"), init)


# --- depth ------------------------------------------------------------------------------------------------


def _float_depth(fr, d: Path, kind: str) -> tuple[Path, list]:
    """The frame's depth written as ``kind``, missing pixels as NaN and +inf; the options that read it."""
    mm = read_depth(fr["depth"], 0.1).astype(np.float64)  # (H, W) mm
    holes = np.where(mm > 0, 0.0, np.nan)
    holes[:, ::2] = np.where(mm[:, ::2] > 0, 0.0, np.inf)
    if kind == "tiff-m":  # a simulator's float32 metres, read by OpenCV's TIFF writer
        p = d / "depth.tiff"
        assert cv2.imwrite(str(p), (mm / 1000.0 + holes).astype(np.float32))
        return p, ["--depth-units", "m"]
    if kind == "tiff-m-guessed":
        p = d / "depth_guess.tif"
        assert cv2.imwrite(str(p), (mm / 1000.0 + holes).astype(np.float32))
        return p, []
    if kind == "npy-mm":
        p = d / "depth.npy"
        np.save(p, (mm + holes).astype(np.float32))
        return p, ["--depth-units", "mm"]
    if kind == "npy-mm-guessed":
        p = d / "depth_guess.npy"
        np.save(p, mm + holes)  # float64
        return p, []
    if kind == "tiff-uint16":  # a 16-bit TIFF: like the PNG, value × depth scale
        p = d / "depth16.tiff"
        assert cv2.imwrite(str(p), np.round(mm / 0.1).astype(np.uint16))
        return p, ["--depth-scale", 0.1]
    if kind == "npy-m-uint16":  # integer NPY × depth scale in metres (scale 0.0001 m = 0.1 mm)
        p = d / "depth16.npy"
        np.save(p, np.round(mm / 0.1).astype(np.uint16))
        return p, ["--depth-scale", 0.0001, "--depth-units", "m"]
    raise AssertionError(kind)


DEPTHS = {  # kind → (units the JSON states, guessed)
    "tiff-m": ("m", False),
    "tiff-m-guessed": ("m", True),
    "npy-mm": ("mm", False),
    "npy-mm-guessed": ("mm", True),
    "tiff-uint16": ("mm", False),
    "npy-m-uint16": ("m", False),
}


@pytest.mark.parametrize("kind", list(DEPTHS))
def test_each_depth_format_reads_as_the_png_and_gives_its_pose(kind, fr, init, reference, tmp_path):
    path, opts = _float_depth(fr, tmp_path, kind)
    units = opts[opts.index("--depth-units") + 1] if "--depth-units" in opts else None
    scale = opts[opts.index("--depth-scale") + 1] if "--depth-scale" in opts else 1.0
    mm, used, how = read_depth_file(path, scale, units, "--depth-scale" in opts)
    png = read_depth(fr["depth"], 0.1)
    assert mm.shape == png.shape and used == DEPTHS[kind][0]
    np.testing.assert_allclose(mm, png, atol=DEPTH_TOL_MM)  # NaN and inf read as 0 (missing), as the PNG's
    assert ("guessed" in how) == DEPTHS[kind][1]
    pose = _pose(fr, tmp_path, init, path, None, ("--K", KARG), *opts)
    _same_pose(pose, reference)
    assert pose["depth_units"] == used and pose["depth_units_from"] == how


def test_bad_depth_files_are_one_line_and_exit_2(fr, tmp_path, capsys):
    base = [fr["mask"], fr["model"], "--K", KARG, "--method", "icp", "--no-icp"]
    exr = tmp_path / "depth.exr"
    exr.write_bytes(b"v/1\x01" + bytes(64))  # the OpenEXR magic: OpenCV here has no EXR reader
    _one_line_exit_2(["register", exr, *base], capsys, str(exr), "cannot read EXR", "TIFF")
    mid = tmp_path / "mid.npy"  # median 50: 50 m or 50 mm?
    np.save(mid, np.full((H, W), 50.0, np.float32))
    _one_line_exit_2(
        ["register", mid, *base], capsys, str(mid), "cannot tell metres from mm", "--depth-units"
    )
    flt, _ = _float_depth(fr, tmp_path, "tiff-m")
    _one_line_exit_2(
        ["register", flt, *base, "--depth-scale", 0.1], capsys, "--depth-scale applies to integer"
    )
    _one_line_exit_2(["register", flt, *base, "--depth-units", "km"], capsys, "--depth-units", "'km'")
    neg = tmp_path / "neg.npy"
    np.save(neg, np.full((H, W), -0.7, np.float32))
    _one_line_exit_2(["register", neg, *base], capsys, str(neg), "negative")
    empty = tmp_path / "nan.npy"
    np.save(empty, np.full((H, W), np.nan, np.float32))
    _one_line_exit_2(["register", empty, *base, "--depth-units", "m"], capsys, str(empty), "all zero")


# --- meshes -----------------------------------------------------------------------------------------------


def _mesh(fr, d: Path, name: str, units: str) -> Path:
    """The frame's PLY (mm) exported by trimesh as ``name`` in ``units``."""
    ply = trimesh.load(fr["model"], process=False)
    mesh = trimesh.Trimesh(ply.vertices / MM_PER[units], ply.faces, process=False)
    p = d / name
    data = mesh.export(file_type=p.suffix[1:])
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


MESHES = {  # file, its units, --mesh-units, what the JSON says was used and the words of why
    "obj in m, auto (size)": ("model.obj", "m", "auto", "m", "metres"),
    "stl in m, auto (size)": ("model.stl", "m", "auto", "m", "metres"),
    "glb in m, told m": ("model.glb", "m", "m", "m", "--mesh-units"),
    "stl in cm, auto (the masked depth)": ("model.stl", "cm", "auto", "cm", "only cm fits"),
    "obj in cm, told cm": ("model.obj", "cm", "cm", "cm", "--mesh-units"),
    "glb in mm, auto (size)": ("model.glb", "mm", "auto", "mm", "across: mm"),
    "stl in m beside models_info.json": ("obj_000001.stl", "m", "auto", "m", "models_info.json"),
}


@pytest.mark.parametrize("case", list(MESHES))
def test_each_mesh_format_and_unit_gives_the_ply_s_pose(case, fr, init, reference, tmp_path, capsys):
    name, units, option, used, why = MESHES[case]
    if name.startswith("obj_"):  # BOP's models_info.json: the diameter in mm
        write_json(tmp_path / "models_info.json", {"1": {"diameter": read_model(fr["model"], 1).diameter}})
    path = _mesh(fr, tmp_path, name, units)
    obj, got, how = resolve_mesh_units(read_model(path, 1), option, lambda d: 100.0 < d < 1000.0)
    np.testing.assert_allclose(
        obj.vertices.min(axis=0), read_model(fr["model"], 1).vertices.min(axis=0), atol=1e-3
    )
    pose = _pose(fr, tmp_path, init, None, path, ("--K", KARG), "--mesh-units", option)
    assert pose["mesh_units"] == used == got and why in pose["mesh_units_from"], pose["mesh_units_from"]
    assert "mesh units" in capsys.readouterr().out
    _same_pose(pose, reference)


def test_mesh_units_that_cannot_be_resolved_are_one_line_and_exit_2(fr, tmp_path, capsys):
    base = [fr["depth"], fr["mask"]]
    opts = ["--K", KARG, "--depth-scale", 0.1, "--method", "icp", "--no-icp"]
    mm = read_model(fr["model"], 1).diameter
    odd = tmp_path / "odd.stl"  # 2.5 across: a 2.5 mm, 2.5 cm or 2.5 m object; the 200 mm drill fits none
    ply = trimesh.load(fr["model"], process=False)
    odd_mesh = trimesh.Trimesh(ply.vertices * 2.5 / mm, ply.faces, process=False)
    odd.write_bytes(odd_mesh.export(file_type="stl"))
    _one_line_exit_2(["register", *base, odd, *opts], capsys, str(odd), "cannot tell the mesh's", "none fits")
    assert _run(["register", *base, odd, *opts, "--mesh-units", "cm", "--force"]) == 0  # told: registered
    capsys.readouterr()
    (tmp_path / "b").mkdir()
    stl = _mesh(fr, tmp_path / "b", "obj_000001.stl", "m")
    info = {"1": {"diameter": 3.0 * mm}}  # 3000× the mesh's size: not 1, 10 or 1000
    write_json(tmp_path / "b" / "models_info.json", info)
    _one_line_exit_2(["register", *base, stl, *opts], capsys, str(stl), "models_info.json says", "3e+03")
    bad = ["register", *base, stl, *opts, "--mesh-units", "inch"]
    _one_line_exit_2(bad, capsys, "--mesh-units", "'inch'")


# --- cameras ----------------------------------------------------------------------------------------------

FX, FY, CX, CY = (float(v) for v in KARG.split(","))
ROS1_YAML = f"""header:
  seq: 42
  stamp:
    secs: 1700000000
    nsecs: 5
  frame_id: "camera_depth_optical_frame"
height: {H}
width: {W}
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [{FX}, 0.0, {CX}, 0.0, {FY}, {CY}, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [{FX}, 0.0, {CX}, 0.0, 0.0, {FY}, {CY}, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
"""
ROS2_YAML = (  # ros2 topic echo: lower-case keys, block lists at the key's indent
    f"header:\n  stamp:\n    sec: 1\n    nanosec: 2\n  frame_id: camera\nheight: {H}\nwidth: {W}\n"
    "distortion_model: plumb_bob\nd:\n"
    + "- 0.0\n" * 5
    + "k:\n"
    + "".join(f"- {v}\n" for v in (FX, 0.0, CX, 0.0, FY, CY, 0.0, 0.0, 1.0))
    + "r: []\nbinning_x: 0\n"
)
CALIBRATION_YAML = f"""# camera_calibration's output
image_width: {W}
image_height: {H}
camera_name: depth
camera_matrix:
  rows: 3
  cols: 3
  data: [{FX}, 0, {CX}, 0, {FY}, {CY}, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
"""
REALSENSE = {  # pyrealsense2's rs.intrinsics, as a JSON
    "width": W,
    "height": H,
    "ppx": CX,
    "ppy": CY,
    "fx": FX,
    "fy": FY,
    "model": "distortion.inverse_brown_conrady",
    "coeffs": [0.0, 0.0, 0.0, 0.0, 0.0],
}
ROS_JSON = {"height": H, "width": W, "distortion_model": "plumb_bob", "d": [0.0] * 5}
ROS_JSON["k"] = [FX, 0.0, CX, 0.0, FY, CY, 0.0, 0.0, 1.0]


def _camera_file(tmp: Path, kind: str) -> Path:
    text = {
        "ros1.yaml": ROS1_YAML,
        "ros2.yaml": ROS2_YAML,
        "calibration.yaml": CALIBRATION_YAML,
        "realsense.json": json.dumps(REALSENSE, indent=2),
        "camera_info.json": json.dumps(ROS_JSON),
        "scene_camera.json": json.dumps({"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}}),
    }[kind]
    p = tmp / kind
    p.write_text(text)
    return p


CAMERAS = {
    "ros1.yaml": "ros",
    "ros2.yaml": "ros",
    "calibration.yaml": "ros",
    "realsense.json": "realsense",
    "camera_info.json": "ros",
    "scene_camera.json": "bop",
}


@pytest.mark.parametrize("kind", list(CAMERAS))
def test_each_camera_file_gives_the_K_of_KARG_and_its_pose(kind, fr, init, reference, tmp_path):
    path = _camera_file(tmp_path, kind)
    cam = read_camera(path)
    np.testing.assert_array_equal(cam.camera.K, io.parse_K([FX, FY, CX, CY]))  # the same numbers, printed
    assert cam.format == CAMERAS[kind]
    assert (cam.camera.width, cam.camera.height) == ((W, H) if kind != "scene_camera.json" else (None, None))
    pose = _pose(fr, tmp_path, init, None, None, ("--camera", path), "--depth-scale", 0.1)
    _same_pose(pose, reference)
    assert pose["camera_format"] == CAMERAS[kind]


def test_distortion_is_refused_unless_the_depth_is_undistorted_and_bad_cameras_are_one_line(
    fr, init, reference, tmp_path, capsys
):
    common = [fr["depth"], fr["mask"], fr["model"], "--depth-scale", 0.1, "--method", "icp", "--no-icp"]
    rs = tmp_path / "rs.json"
    rs.write_text(json.dumps({**REALSENSE, "coeffs": [0.1, -0.05, 0.0, 0.0, 0.0]}))
    _one_line_exit_2(["register", *common, "--camera", rs], capsys, str(rs), "non-zero", "--undistorted")
    ros = tmp_path / "ros.yaml"
    ros.write_text(ROS1_YAML.replace("D: [0.0, 0.0,", "D: [0.0, 0.01,"))
    _one_line_exit_2(["register", *common, "--camera", ros], capsys, str(ros), "plumb_bob", "--undistorted")
    pose = _pose(fr, tmp_path, init, None, None, ("--camera", rs), "--depth-scale", 0.1, "--undistorted")
    _same_pose(pose, reference)  # told undistorted: the pinhole K, as --K
    small = tmp_path / "small.json"
    small.write_text(json.dumps({**REALSENSE, "width": 320, "height": 240}))
    _one_line_exit_2(["register", *common, "--camera", small], capsys, str(small), "320x240", "640x480")
    unknown = tmp_path / "what.json"
    unknown.write_text(json.dumps({"focal": 600}))
    _one_line_exit_2(["register", *common, "--camera", unknown], capsys, str(unknown), "not a camera file")
    yaml = _camera_file(tmp_path, "ros1.yaml")
    _one_line_exit_2(["register", *common, "--camera", f"{yaml}:3"], capsys, "only a BOP scene_camera")
    broken = tmp_path / "broken.yaml"
    broken.write_text("K: [1, 2\nthis line has no colon\n")
    _one_line_exit_2(["register", *common, "--camera", broken], capsys, str(broken), "YAML line 2")


# --- pose units -------------------------------------------------------------------------------------------


def test_pose_units_m_writes_t_in_metres_and_reads_back_as_init(fr, init, reference, tmp_path, capsys):
    pose = _pose(fr, tmp_path, init, None, None, ("--K", KARG), "--pose-units", "m")
    assert pose["pose_units"] == "m" and reference["pose_units"] == "mm"
    np.testing.assert_allclose(pose["t"], np.array(reference["t"]) / 1000.0, rtol=1e-12)
    np.testing.assert_allclose(pose["cam_t_m2c"], np.array(reference["cam_t_m2c"]) / 1000.0, rtol=1e-12)
    np.testing.assert_allclose(pose["R"], reference["R"], atol=0)
    assert "t (m)" in capsys.readouterr().out
    back = tmp_path / "back.json"  # the metres pose as --init: ICP starts where it ended, in mm
    write_json(back, {k: pose[k] for k in ("R", "t", "pose_units")})
    again = _pose(fr, tmp_path, back)
    _same_pose(again, reference)
    args = ["register", fr["depth"], fr["mask"], fr["model"], "--K", KARG, "--pose-units", "km"]
    _one_line_exit_2(args, capsys, "--pose-units", "'km'")


# --- the README's camera example --------------------------------------------------------------------------


def test_the_readme_s_realsense_example_runs_as_written(tmp_path, monkeypatch, capsys):
    """The README's intrinsics JSON and register command, verbatim, on a rendered frame of the test drill
    written as a RealSense user has it: float32 metres in a TIFF, the STL in metres."""
    import re
    import shlex

    from posereg.geometry.render import DepthRenderer
    from posereg.geometry.transforms import rotation_error_deg
    from posereg.synth.objects import make_object

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("A RealSense frame end to end") :]
    intrinsics = re.search(r"```json\n(.*?)```", section, re.S)[1]
    command = re.search(r"```bash\n(.*?)```", section, re.S)[1]
    argv = shlex.split(re.sub(r"#.*", "", command.replace("\\\n", " ")))
    assert argv[:2] == ["posereg", "register"]
    cam = read_camera_text(tmp_path, intrinsics)
    mesh = make_object("drill", 200.0, np.random.default_rng(1))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    depth, label = DepthRenderer(cam.K, cam.width, cam.height).render([(V, F)], [(R_GT, T_GT)])
    monkeypatch.chdir(tmp_path)
    assert cv2.imwrite("depth.tiff", np.where(depth > 0, depth / 1000.0, np.nan).astype(np.float32))
    write_mask(tmp_path / "mask.png", label == 0)
    Path("part.stl").write_bytes(trimesh.Trimesh(V / 1000.0, F).export(file_type="stl"))
    assert main(argv[1:]) == 0, capsys.readouterr().err
    pose = json.loads(Path("pose.json").read_text())
    assert pose["pose_units"] == "m" and pose["depth_units"] == "m" and pose["mesh_units"] == "m"
    assert pose["camera_format"] == "realsense"
    # a noise-free render: the pose is the GT to ICP's convergence (the test_cli_register bounds)
    assert rotation_error_deg(np.array(pose["R"]), R_GT) < 2.0
    assert np.linalg.norm(np.array(pose["t"]) * 1000.0 - T_GT) < 5.0


def read_camera_text(tmp: Path, text: str):
    p = tmp / "intrinsics.json"
    p.write_text(text)
    return read_camera(p).camera


def test_a_small_mesh_in_mm_that_cm_would_also_fit_stays_mm():
    """Between 2 and 50 across, mm wins when the masked depth fits it (as register read every mesh before)."""
    V = np.array([[0, 0, 0], [30.0, 0, 0], [0, 30.0, 0], [0, 0, 30.0]])
    F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    model = ObjectModel(1, V, F, float(np.linalg.norm(V[1] - V[2])), path=Path("part.stl"))
    obj, used, how = resolve_mesh_units(model, "auto", lambda d: 10.0 < d < 1000.0)  # mm and cm fit
    assert used == "mm" and obj.diameter == model.diameter and "cm too" in how
    obj, used, how = resolve_mesh_units(model, "auto", lambda d: 100.0 < d < 1000.0)  # only cm fits
    assert used == "cm" and obj.diameter == pytest.approx(10 * model.diameter) and "only cm" in how
