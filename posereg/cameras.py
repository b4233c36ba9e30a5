"""Camera files as cameras and robot stacks write them, told apart by content in :func:`read_camera`.

A BOP scene_camera.json ({im_id: {cam_K, depth_scale}}), a ROS CameraInfo message as YAML or JSON (K or k,
D or d, width, height, distortion_model; ROS 1 and ROS 2 spellings) and a RealSense-style intrinsics JSON
(fx, fy, ppx, ppy, width, height, coeffs, model). PyYAML is not a dependency: :func:`parse_yaml` reads the
subset ``rostopic echo`` / ``ros2 topic echo`` print (nested mappings, flow and block lists of scalars).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from posereg.bop import io
from posereg.bop.types import Camera
from posereg.errors import input_error


@dataclass(frozen=True)
class CameraFile:
    """What a camera file says: the camera, its format's name and its distortion (model, coefficients)."""

    camera: Camera
    format: str  # "bop", "ros", "realsense"
    distortion_model: str | None = None
    distortion: tuple[float, ...] = ()


def _scalar(s: str) -> Any:
    s = s.strip()
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "\"'":
        return s[1:-1]
    for kind in (int, float):
        try:
            return kind(s)
        except ValueError:
            pass
    return {"true": True, "false": False, "null": None, "~": None}.get(s.lower(), s)


def _value(s: str) -> Any:
    s = s.strip()
    if s.startswith("[") and s.endswith("]"):
        return [_scalar(v) for v in s[1:-1].split(",") if v.strip()]
    return _scalar(s)


def parse_yaml(text: str, path: str | Path) -> dict:
    """The YAML subset of a CameraInfo echo → a dict: ``key: value`` mappings nested by indentation, flow
    lists ``[1, 2]`` and block lists ``- 1`` of scalars, comments, ``---`` (the first document only)."""
    lines = []
    for raw in text.splitlines():
        line = raw.split(" #")[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if line.strip() in ("---", "..."):
            if lines:
                break
            continue
        if line.strip():
            lines.append((len(line) - len(line.lstrip()), line.strip()))
    root: dict = {}
    stack: list[tuple[int, Any]] = [(-1, root)]  # (indent its entries lie beyond, container)
    pending: tuple[dict, str, int] | None = None  # a key with no value yet (and its indent)
    for n, (indent, line) in enumerate(lines):
        item = line == "-" or line.startswith("- ")
        if pending is not None:
            parent, key, at = pending
            if item and indent >= at:  # ROS 2 prints a list at its key's indent
                parent[key] = []
            elif indent > at:
                parent[key] = {}
            else:
                parent[key] = None
            if parent[key] is not None:
                stack.append((indent - 1, parent[key]))
            pending = None
        while len(stack) > 1 and (stack[-1][0] >= indent or (isinstance(stack[-1][1], list) and not item)):
            stack.pop()
        container = stack[-1][1]
        if item:
            if not isinstance(container, list):
                raise input_error(path, f"YAML line {n + 1}: a list item where a key was expected")
            container.append(_value(line[1:]))
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise input_error(path, f"YAML line {n + 1}: expected 'key: value', got {line!r}")
        if rest.strip():
            container[key.strip()] = _value(rest)
        else:
            pending = (container, key.strip(), indent)
    if pending is not None:
        pending[0][pending[1]] = None
    return root


def _load(path: Path) -> Any:
    """A camera file's content: JSON when it opens with ``{`` or ``[``, else the YAML subset."""
    if not path.is_file():
        raise input_error(path, "file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise input_error(path, f"cannot read the camera file ({type(e).__name__})") from None
    if text.lstrip()[:1] in ("{", "["):
        return io.load_json(path)
    return parse_yaml(text, path)


def _first(d: dict, *keys: str) -> Any:
    return next((d[k] for k in keys if k in d), None)


def _size(path: Path, d: dict, w_key: str, h_key: str) -> tuple[int | None, int | None]:
    out = []
    for key in (w_key, h_key):
        v = d.get(key)
        if v in (None, 0):
            out.append(None)
            continue
        n = io._number(path, key, v)
        if n != int(n) or n < 0:
            raise input_error(path, f"{key} is not an image size ({v!r})")
        out.append(int(n))
    return out[0], out[1]


def _coefficients(path: Path, key: str, v: Any) -> tuple[float, ...]:
    if v is None:
        return ()
    if not isinstance(v, list):
        raise input_error(path, f"{key} is not a list of numbers")
    return tuple(io._number(path, f"{key}[{i}]", x) for i, x in enumerate(v))


def _ros(path: Path, d: dict) -> CameraFile:
    K = _first(d, "K", "k")
    if isinstance(K, dict) and "data" in K:  # a camera_calibration YAML's camera_matrix: {rows, cols, data}
        K = K["data"]
    K = io.parse_K(io._matrix(path, "K", K, (9,)), path)
    D = _first(d, "D", "d")
    w, h = _size(path, d, "width", "height")
    cam = Camera(K=K, width=w, height=h)
    return CameraFile(cam, "ros", d.get("distortion_model"), _coefficients(path, "D", D))


def _realsense(path: Path, d: dict) -> CameraFile:
    fx, fy, cx, cy = (io._number(path, k, d[k]) for k in ("fx", "fy", "ppx", "ppy"))
    w, h = _size(path, d, "width", "height")
    cam = Camera(K=io.parse_K([fx, fy, cx, cy], path), width=w, height=h)
    model = d.get("model")
    return CameraFile(
        cam,
        "realsense",
        None if model is None else str(model),
        _coefficients(path, "coeffs", d.get("coeffs")),
    )


def _bop(path: Path, im: str, depth_scale: float | None) -> CameraFile:
    cams = io.read_scene_camera(path, depth_scale)
    if im:
        try:
            im_id = int(im)
        except ValueError:
            raise input_error(path, f"image id {im!r} is not an integer") from None
        if im_id not in cams:
            raise input_error(path, f"no image {im_id} (has {', '.join(map(str, sorted(cams)[:10]))})")
        return CameraFile(cams[im_id], "bop")
    if len(cams) != 1:
        raise input_error(path, f"holds {len(cams)} images: choose one with {path}:IM_ID")
    return CameraFile(next(iter(cams.values())), "bop")


def read_camera(path: str | Path, im: str = "", depth_scale: float | None = None) -> CameraFile:
    """The camera in ``path``, its format told from the content: a BOP scene_camera (keys are image ids;
    ``im``, the image id after ``FILE:``), a ROS CameraInfo (K or k) or a RealSense intrinsics (fx, ppx)."""
    path = Path(path)
    d = _load(path)
    if not isinstance(d, dict) or not d:
        raise input_error(path, "expected a camera: a JSON or YAML mapping")
    if all(str(k).isdigit() for k in d):
        return _bop(path, im, depth_scale)
    if im:
        raise input_error(path, f"only a BOP scene_camera.json has image ids (:{im}); this is not one")
    if "K" in d or "k" in d or "camera_matrix" in d:
        if (
            "camera_matrix" in d
        ):  # camera_calibration's YAML: image_width, camera_matrix, distortion_coefficients
            d = {
                "K": d["camera_matrix"],
                "D": (d.get("distortion_coefficients") or {}).get("data"),
                "width": d.get("image_width"),
                "height": d.get("image_height"),
                "distortion_model": d.get("distortion_model"),
            }
        return _ros(path, d)
    if {"fx", "fy", "ppx", "ppy"} <= set(d):
        return _realsense(path, d)
    keys = ", ".join(sorted(map(str, d))[:8])
    raise input_error(
        path,
        f"not a camera file posereg knows (keys {keys}): expected a BOP scene_camera.json, a ROS CameraInfo "
        "(K, D, width, height) or a RealSense intrinsics JSON (fx, fy, ppx, ppy, coeffs)",
    )


def check_distortion(cam: CameraFile, path: str | Path, undistorted: bool) -> None:
    """Refuse non-zero distortion coefficients unless the user says the depth is already undistorted:
    posereg back-projects with the pinhole K alone."""
    if undistorted or not any(abs(c) > 0 for c in cam.distortion):
        return
    coeffs = " ".join(f"{c:g}" for c in cam.distortion)
    model = f" ({cam.distortion_model})" if cam.distortion_model else ""
    raise input_error(
        path,
        f"the camera has non-zero distortion{model}: {coeffs}; posereg uses the pinhole K only: undistort "
        "the depth first, or say it already is with --undistorted",
    )
