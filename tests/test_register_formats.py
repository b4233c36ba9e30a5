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
from posereg.cli import main
from posereg.geometry.transforms import axis_angle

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
    io.write_json(p, {"R": R0.tolist(), "t": (T_GT + [6.0, -4.0, 8.0]).tolist()})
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
    mm = io.read_depth(fr["depth"], 0.1).astype(np.float64)  # (H, W) mm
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
    mm, used, how = io.read_depth_file(path, scale, units, "--depth-scale" in opts)
    png = io.read_depth(fr["depth"], 0.1)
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
    mesh = trimesh.Trimesh(ply.vertices / io.MM_PER[units], ply.faces, process=False)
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
        io.write_json(
            tmp_path / "models_info.json", {"1": {"diameter": io.read_model(fr["model"], 1).diameter}}
        )
    path = _mesh(fr, tmp_path, name, units)
    obj, got, how = io.resolve_mesh_units(io.read_model(path, 1), option, lambda d: 100.0 < d < 1000.0)
    np.testing.assert_allclose(
        obj.vertices.min(axis=0), io.read_model(fr["model"], 1).vertices.min(axis=0), atol=1e-3
    )
    pose = _pose(fr, tmp_path, init, None, path, ("--K", KARG), "--mesh-units", option)
    assert pose["mesh_units"] == used == got and why in pose["mesh_units_from"], pose["mesh_units_from"]
    assert "mesh units" in capsys.readouterr().out
    _same_pose(pose, reference)
