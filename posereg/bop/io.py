"""Readers of a BOP dataset's JSON files (docs/DESIGN.md §6): models_info, scene_camera, scene_gt,
scene_gt_info, targets, and the intrinsics K they hold; the image files are :mod:`posereg.bop.images`, the
meshes :mod:`posereg.bop.models`.

Each reader validates what it reads and raises :class:`~posereg.errors.PoseregError`
naming the file and the problem, so the CLI can report bad input on one line.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from posereg.bop.types import Camera, GTInfo, GTPose, Target
from posereg.errors import input_error


def sensor_name(base: str, sensor: str | None) -> str:
    """A scene file or folder's name in a BOP24 per-sensor layout: ``scene_camera.json`` →
    ``scene_camera_<sensor>.json``, ``depth`` → ``depth_<sensor>``; no sensor: ``base`` unchanged."""
    if not sensor:
        return base
    stem, dot, ext = base.partition(".")
    return f"{stem}_{sensor}{dot}{ext}"


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def load_json(path: str | Path) -> Any:
    """Load JSON, refusing NaN/Infinity (Python's json accepts them; BOP files never hold them)."""
    path = Path(path)
    if not path.is_file():
        raise input_error(path, "file not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f, parse_constant=_reject_constant)
    except ValueError as e:
        raise input_error(path, f"invalid JSON ({e})") from None


def _matrix(path: Path, key: str, values: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise input_error(path, f"{key} is not a list of numbers") from None
    if a.size != int(np.prod(shape)):
        raise input_error(path, f"{key} has {a.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(a)):
        raise input_error(path, f"{key} holds a non-finite number")
    return a.reshape(shape)


def _number(path: Path, key: str, value: Any) -> float:
    """A finite float, or an error naming ``key`` in ``path``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise input_error(path, f"{key} is not a number ({value!r})") from None
    if not math.isfinite(v):
        raise input_error(path, f"{key} is not finite")
    return v


def _entry(path: Path, what: str, e: Any) -> dict:
    """A JSON object, or an error saying which entry is malformed."""
    if not isinstance(e, dict):
        raise input_error(path, f"{what} is not a JSON object")
    return e


def _int_keys(path: Path, d: Any) -> dict[int, Any]:
    if not isinstance(d, dict):
        raise input_error(path, "expected a JSON object keyed by id")
    out = {}
    for k, v in d.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise input_error(path, f"key {k!r} is not an integer id") from None
    return out


def read_models_info(path: str | Path) -> dict[int, dict]:
    """models_info.json → {obj_id: {diameter, symmetries_discrete [(4,4)], symmetries_continuous}}."""
    path = Path(path)
    info = _int_keys(path, load_json(path))
    out: dict[int, dict] = {}
    for obj_id, e in info.items():
        if not isinstance(e, dict) or "diameter" not in e:
            raise input_error(path, f"object {obj_id} has no diameter")
        d = _number(path, f"object {obj_id} diameter", e["diameter"])
        if d <= 0:
            raise input_error(path, f"object {obj_id} has diameter {d}")
        syms = [
            _matrix(path, f"obj {obj_id} symmetries_discrete", s, (4, 4))
            for s in e.get("symmetries_discrete", [])
        ]
        cont = []
        for s in e.get("symmetries_continuous", []):
            if not isinstance(s, dict) or "axis" not in s:
                raise input_error(path, f"obj {obj_id} symmetries_continuous entry has no axis")
            name = f"obj {obj_id} symmetries_continuous"
            axis = _matrix(path, f"{name} axis", s["axis"], (3,))
            offset = _matrix(path, f"{name} offset", s.get("offset", [0, 0, 0]), (3,))
            cont.append({"axis": axis, "offset": offset})
        out[obj_id] = {**e, "diameter": d, "symmetries_discrete": syms, "symmetries_continuous": cont}
    return out


def parse_K(values: Any, where: str | Path | None = None) -> np.ndarray:
    """A (3, 3) intrinsic matrix from 9 numbers or (fx, fy, cx, cy); refuses zero focal lengths."""
    try:
        a = np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise input_error(where, "camera intrinsics are not numbers") from None
    if a.size == 4:
        fx, fy, cx, cy = a
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    elif a.size == 9:
        K = a.reshape(3, 3)
    else:
        raise input_error(where, f"camera intrinsics need 4 (fx,fy,cx,cy) or 9 numbers, got {a.size}")
    if not np.all(np.isfinite(K)):
        raise input_error(where, "camera intrinsics hold a non-finite number")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise input_error(where, f"focal length must be positive (fx={K[0, 0]}, fy={K[1, 1]})")
    if not (np.allclose(K[2], [0.0, 0.0, 1.0]) and K[1, 0] == 0.0):
        raise input_error(
            where,
            f"camera intrinsics must be row-major [fx 0 cx; 0 fy cy; 0 0 1], got bottom row "
            f"{' '.join(f'{v:g}' for v in K[2])} and K[1,0] = {K[1, 0]:g} (column order?)",
        )
    return K


# A focal length outside these multiples of the larger image side is a field of view above ~170° or
# below ~1°: a K in other units or for another resolution, not a real camera.
FOCAL_RANGE_REL = (0.05, 50.0)


def check_K(K: np.ndarray, width: int, height: int, where: str | Path | None = None) -> None:
    """Refuse intrinsics that cannot belong to a ``width`` × ``height`` image: the principal point
    outside the image, or focal lengths implausible for its size (see FOCAL_RANGE_REL)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise input_error(where, f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image")
    lo, hi = (r * max(width, height) for r in FOCAL_RANGE_REL)
    if not (lo <= fx <= hi and lo <= fy <= hi):
        raise input_error(
            where,
            f"focal lengths fx={fx:g}, fy={fy:g} are implausible for a {width}x{height} image "
            f"(expected {lo:g} to {hi:g} px)",
        )


def read_scene_camera(path: str | Path, depth_scale: float | None = None) -> dict[int, Camera]:
    """scene_camera.json → {im_id: Camera}.

    depth_scale is required, as the BOP format requires it (a missing one is not 1: YCB-V's is 0.1);
    ``depth_scale`` given explicitly (register's --depth-scale) replaces it and may stand in for it."""
    path = Path(path)
    out = {}
    for im_id, e in _int_keys(path, load_json(path)).items():
        if "cam_K" not in _entry(path, f"image {im_id}", e):
            raise input_error(path, f"image {im_id} has no cam_K")
        K = parse_K(_matrix(path, f"image {im_id} cam_K", e["cam_K"], (9,)), f"{path} (image {im_id})")
        if depth_scale is None and "depth_scale" not in e:
            raise input_error(
                path,
                f"image {im_id} has no depth_scale (the BOP format requires it; register: --depth-scale)",
            )
        scale = _number(
            path, f"image {im_id} depth_scale", e["depth_scale"] if depth_scale is None else depth_scale
        )
        if scale <= 0:
            raise input_error(path, f"image {im_id} has depth_scale {scale}")
        out[im_id] = Camera(K=K, depth_scale=scale, width=e.get("width"), height=e.get("height"))
    return out


def read_scene_gt(path: str | Path) -> dict[int, list[GTPose]]:
    """scene_gt.json → {im_id: [GTPose]} (rotations taken as given; real GT is not exactly orthonormal)."""
    path = Path(path)
    out = {}
    for im_id, lst in _int_keys(path, load_json(path)).items():
        if not isinstance(lst, list):
            raise input_error(path, f"image {im_id} is not a list of GT entries")
        poses = []
        for i, e in enumerate(lst):
            e = _entry(path, f"image {im_id} gt {i}", e)
            try:
                R = _matrix(path, f"image {im_id} gt {i} cam_R_m2c", e["cam_R_m2c"], (3, 3))
                t = _matrix(path, f"image {im_id} gt {i} cam_t_m2c", e["cam_t_m2c"], (3,))
                poses.append(GTPose(obj_id=int(e["obj_id"]), R=R, t=t))
            except KeyError as k:
                raise input_error(path, f"image {im_id} gt {i} lacks {k}") from None
            except (TypeError, ValueError):
                raise input_error(path, f"image {im_id} gt {i} obj_id is not an integer") from None
        out[im_id] = poses
    return out


def read_scene_gt_info(path: str | Path) -> dict[int, list[GTInfo]]:
    """scene_gt_info.json → {im_id: [GTInfo]}."""
    path = Path(path)
    out = {}
    for im_id, lst in _int_keys(path, load_json(path)).items():
        if not isinstance(lst, list):
            raise input_error(path, f"image {im_id} is not a list of GT info entries")
        infos = []
        for i, e in enumerate(lst):
            e = _entry(path, f"image {im_id} gt {i}", e)
            try:
                infos.append(
                    GTInfo(
                        bbox_obj=[int(v) for v in e.get("bbox_obj", [-1, -1, -1, -1])],
                        bbox_visib=[int(v) for v in e.get("bbox_visib", [-1, -1, -1, -1])],
                        px_count_all=int(e.get("px_count_all", 0)),
                        px_count_valid=int(e["px_count_valid"]),
                        px_count_visib=int(e["px_count_visib"]),
                        visib_fract=float(e["visib_fract"]),
                    )
                )
            except KeyError as k:
                raise input_error(path, f"image {im_id} gt {i} lacks {k}") from None
            except (TypeError, ValueError):
                raise input_error(path, f"image {im_id} gt {i} holds a non-numeric count") from None
            if not math.isfinite(infos[-1].visib_fract):
                raise input_error(path, f"image {im_id} gt {i} visib_fract is not finite")
        out[im_id] = infos
    return out


def read_targets(path: str | Path) -> list[Target]:
    """test_targets_bop19.json → [Target]."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise input_error(path, "expected a JSON list of targets")
    if data and all(isinstance(e, dict) and "obj_id" not in e for e in data):
        raise input_error(
            path,
            "names images only (scene_id, im_id): a 6D detection targets file, as test_targets_bop24.json; "
            "localization targets name obj_id and inst_count",
        )
    try:
        targets = [
            Target(int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"]), int(e.get("inst_count", 1)))
            for e in data
        ]
    except (KeyError, TypeError, ValueError) as e:
        raise input_error(path, f"malformed target entry ({type(e).__name__}: {e})") from None
    for k, t in enumerate(targets):  # a target of no instance asks for nothing: a typo, not a request
        if t.inst_count < 1:
            raise input_error(
                path,
                f"target {k} (scene {t.scene_id}, image {t.im_id}, obj {t.obj_id}): inst_count "
                f"{t.inst_count}, must be ≥ 1",
            )
    return merge_targets(targets)


def merge_targets(targets: list[Target]) -> list[Target]:
    """One target per (scene, image, object), first-seen order, the largest inst_count of its
    duplicates (a target listed twice would otherwise be estimated, and written, twice)."""
    merged: dict[tuple[int, int, int], Target] = {}
    for t in targets:
        key = (t.scene_id, t.im_id, t.obj_id)
        if key not in merged or t.inst_count > merged[key].inst_count:
            merged[key] = t if key not in merged else Target(*key, t.inst_count)
    return list(merged.values())
