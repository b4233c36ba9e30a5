"""How a depth frame is read, for ``register`` and ``track``: the camera (``--K`` or a camera file), the
depth's and the mesh's units, checked against each other before any work; an initial pose file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.images import read_depth_file
from posereg.bop.types import Camera
from posereg.errors import PoseregError, input_error
from posereg.geometry.transforms import is_rotation, rotation_defect
from posereg.settings import setting
from posereg.units import MM_PER


def parse_camera(
    K: str | None, camera: str | None, depth_scale: float | None = None, undistorted: bool = False
) -> tuple[Camera, str]:
    """``--K fx,fy,cx,cy`` (or 9 numbers) or ``--camera FILE[:IM_ID]`` (a BOP scene_camera, a ROS CameraInfo
    YAML / JSON or a RealSense intrinsics JSON: :func:`posereg.cameras.read_camera`) → (Camera, its format);
    ``depth_scale``, --depth-scale, overrides the camera file's. Non-zero distortion needs ``undistorted``."""
    from posereg import cameras

    if (K is None) == (camera is None):
        raise PoseregError("give the intrinsics with exactly one of --K fx,fy,cx,cy or --camera CAMERA_FILE")
    if K is not None:
        try:
            values = [float(v) for v in K.replace(" ", ",").split(",") if v]
        except ValueError:
            raise input_error("--K", f"{K!r} is not a comma-separated list of numbers") from None
        return Camera(io.parse_K(values, "--K")), "--K"
    path, im = split_camera(camera)
    found = cameras.read_camera(path, im, depth_scale)
    cameras.check_distortion(found, path, undistorted)
    cam = found.camera
    if depth_scale is not None:
        cam = Camera(cam.K, depth_scale, cam.width, cam.height)
    return cam, found.format


def split_camera(camera: str) -> tuple[str, str]:
    """``scene_camera.json[:IM_ID]`` → (the file, the image id or '')."""
    path, _, im = camera.rpartition(":") if ":" in camera and not Path(camera).is_file() else (camera, "", "")
    return path, im


@dataclass(frozen=True)
class FrameSettings:
    """How a depth frame is read: the camera, the depth's and the mesh's units (register and track)."""

    K: str | None = setting(None, "Intrinsics fx,fy,cx,cy (or 9 numbers, row-major).", everyday=True)
    camera: str | None = setting(
        None,
        "A camera file: BOP scene_camera.json[:IM_ID] (K and depth_scale), a ROS CameraInfo YAML or "
        "JSON, or a RealSense intrinsics JSON (fx, fy, ppx, ppy, coeffs); told apart by content.",
        everyday=True,
    )
    undistorted: bool = setting(
        False,
        "The depth is already undistorted: accept a camera with non-zero distortion coefficients "
        "(posereg uses the pinhole K only; without this they are refused).",
        flag="--undistorted",
    )
    depth_units: str | None = setting(
        None,
        "mm | m: what a depth value (times the depth scale, for integer images) measures (default: mm"
        " for integer images; for float images guessed from the values' range, and said).",
    )
    mesh_units: str = setting(
        "auto",
        "mm | cm | m | auto: the model's units. auto: the models_info beside the mesh, else its size "
        "(under 2 across: m; 50 or more: mm; between, the unit the masked depth fits, mm first).",
    )
    depth_scale: float | None = setting(
        None, "Integer depth: --depth-units (mm) per stored unit (default 1, or the camera's)."
    )


def read_frame(s: FrameSettings, depth: Path) -> tuple[Camera, str, np.ndarray, str, str]:
    """The camera and the depth as ``s`` says to read them, checked against each other → (camera, its
    format, depth (H, W) mm, the depth's units, how they were chosen)."""
    K, camera, depth_scale = s.K, s.camera, s.depth_scale
    cam, cam_format = parse_camera(K, camera, depth_scale, s.undistorted)
    scale = depth_scale if depth_scale is not None else cam.depth_scale
    depth_mm, depth_used, depth_how = read_depth_file(depth, scale, s.depth_units, depth_scale is not None)
    cam_where = "--K" if K is not None else split_camera(camera)[0]
    h, w = depth_mm.shape
    if (cam.width, cam.height) != (None, None) and (cam.width, cam.height) != (w, h):
        raise input_error(cam_where, f"the camera is {cam.width}x{cam.height}, the depth {depth} is {w}x{h}")
    io.check_K(cam.K, w, h, "--K" if K is not None else camera)
    return cam, cam_format, depth_mm, depth_used, depth_how


def check_options(
    min_score: float | None,
    depth_scale: float | None,
    depth_units: str | None,
    mesh_units: str,
    pose_units: str,
) -> None:
    """Numbers and unit names, before any file is read."""
    if min_score is not None and not 0 <= min_score <= 1:
        raise input_error("--min-score", f"must lie in [0, 1] (scores do), got {min_score}")
    if depth_scale is not None and (not np.isfinite(depth_scale) or depth_scale <= 0):
        raise input_error("--depth-scale", f"must be positive, got {depth_scale}")
    for option, value, allowed in (
        ("--depth-units", depth_units, (None, "mm", "m")),
        ("--mesh-units", mesh_units, ("auto", "mm", "cm", "m")),
        ("--pose-units", pose_units, ("mm", "m")),
    ):
        if value not in allowed:
            raise input_error(option, f"{value!r} is not one of {', '.join(a for a in allowed if a)}")


def read_init(path: Path) -> np.ndarray:
    """4×4 initial pose from a JSON with R (3×3) or cam_R_m2c (9) and t or cam_t_m2c (mm), as --out writes."""
    d = io.load_json(path)
    try:
        R = np.asarray(d["R"] if "R" in d else d["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(d["t"] if "t" in d else d["cam_t_m2c"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise input_error(
            path, "expected R (3x3) and t (3, mm), or cam_R_m2c (9) and cam_t_m2c (3)"
        ) from None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise input_error(path, "initial pose holds a non-finite number")
    if not is_rotation(R):
        off, det = rotation_defect(R)
        raise input_error(path, f"R is not a rotation (|RᵀR − I| = {off:.3g}, det = {det:.3g})")
    units = d.get("pose_units", "mm")
    if units not in MM_PER:
        raise input_error(path, f"pose_units {units!r} is not mm, cm or m")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t * MM_PER[units]
    return T
