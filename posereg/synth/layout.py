"""The BOP file layout of a generated dataset (docs/SYNTH.md, "Layout"): models/ and models_eval/,
camera.json, each image's depth, RGB and masks, each scene's scene_camera / scene_gt / scene_gt_info JSON,
and test_targets_bop19.json (test_targets_bop24.json on request); with a sensor, the scene files and
folders are named per sensor, as BOP24's (scene_camera_<sensor>.json, depth_<sensor>/, …); every file
written atomically (:mod:`posereg.fsutil`)."""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from posereg.bop import io
from posereg.bop.images import write_depth, write_mask
from posereg.bop.models import write_model_ply
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.fsutil import atomic_write, write_json
from posereg.synth.render import ImageRender, Instance, bbox

DEPTH_SCALE = 1.0  # depth PNG value × DEPTH_SCALE = mm


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """An (H, W, 3) uint8 RGB image as a PNG."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())


def _gt_info(inst: Instance, depth: np.ndarray) -> dict:
    """scene_gt_info entry of one instance: it describes the exact masks (docs/SYNTH.md, "Layout")."""
    n_all, n_vis = int(inst.mask.sum()), int(inst.visib.sum())
    return {
        "bbox_obj": inst.bbox_obj,
        "bbox_visib": bbox(inst.visib),
        "px_count_all": n_all,
        "px_count_valid": int((inst.mask & (depth > 0)).sum()),
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
    }


def check_sensor(sensor: str | None) -> None:
    """Refuse a sensor name that cannot end a file name (letters, digits and '-' only)."""
    if sensor is not None and not re.fullmatch(r"[A-Za-z0-9-]+", sensor):
        raise PoseregError(f"a sensor name is letters, digits and '-' (it ends file names), got {sensor!r}")


def write_image(
    scene_dir: Path, im_id: int, image: ImageRender, sensor: str | None = None
) -> tuple[list[dict], list[dict], dict]:
    """Write one image's rgb, depth, mask and mask_visib files (``sensor``: in rgb_<sensor>/, … as BOP24's
    per-sensor layout); return its scene_gt, scene_gt_info and scene_camera entries."""

    def at(folder: str, name: str) -> Path:
        return scene_dir / io.sensor_name(folder, sensor) / name

    write_rgb(at("rgb", f"{im_id:06d}.png"), image.rgb)
    write_depth(at("depth", f"{im_id:06d}.png"), image.depth, DEPTH_SCALE)
    gts, infos = [], []
    for g, inst in enumerate(image.instances):
        write_mask(at("mask", f"{im_id:06d}_{g:06d}.png"), inst.mask)
        write_mask(at("mask_visib", f"{im_id:06d}_{g:06d}.png"), inst.shown)
        gts.append(
            {
                "cam_R_m2c": [float(v) for v in inst.R.ravel()],
                "cam_t_m2c": [float(v) for v in inst.t],
                "obj_id": inst.obj_id,
            }
        )
        infos.append(_gt_info(inst, image.depth))
    camera = {
        "cam_K": [float(v) for v in image.K.ravel()],
        "depth_scale": DEPTH_SCALE,
        "cam_R_w2c": [float(v) for v in image.R_w2c.ravel()],
        "cam_t_w2c": [float(v) for v in image.t_w2c],
    }
    return gts, infos, camera


def write_scene(scene_dir: Path, cameras: dict, gts: dict, infos: dict, sensor: str | None = None) -> None:
    """A scene's scene_camera.json, scene_gt.json and scene_gt_info.json ({im_id as str: entry});
    ``sensor``: scene_camera_<sensor>.json, …"""
    files = {"scene_camera.json": cameras, "scene_gt.json": gts, "scene_gt_info.json": infos}
    for name, entries in files.items():
        write_json(scene_dir / io.sensor_name(name, sensor), entries)


def write_camera(root: Path, K: np.ndarray, size: tuple[int, int]) -> None:
    """The dataset's camera.json: intrinsics K (3, 3), image size (width, height), depth scale."""
    W, H = size
    cam = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": DEPTH_SCALE, "fx": K[0, 0], "fy": K[1, 1]}
    write_json(root / "camera.json", {**cam, "height": H, "width": W})


def copy_file(src: Path, dst: Path) -> None:
    with atomic_write(dst, "wb") as f:
        f.write(src.read_bytes())


def _texture_files(ply: Path) -> list[str]:
    """The texture images a PLY names in its header (``comment TextureFile NAME``), relative to it."""
    with open(ply, "rb") as f:
        head = f.read(4096)
    head = head.split(b"end_header")[0].decode("ascii", errors="replace")
    return [
        line.split(None, 2)[2].strip()
        for line in head.splitlines()
        if line.startswith("comment TextureFile ")
    ]


def write_models(root: Path, models: Sequence[ObjectModel], models_dir: Path | None) -> None:
    """models/ and models_eval/: the given BOP files byte for byte (a models_info.json cut to the models
    placed when only some are), or the procedural meshes (their painted, finer copies when they have
    colour)."""
    for sub in ("models", "models_eval"):
        src_dir = models_dir
        if models_dir is not None and sub == "models_eval" and (models_dir.parent / sub).is_dir():
            src_dir = models_dir.parent / sub  # the dataset's own resampled eval models
        for m in models:
            dst = root / sub / f"obj_{m.obj_id:06d}.ply"
            if src_dir is None and m.painted is not None:
                write_model_ply(dst, m.painted.vertices, m.painted.faces, m.painted.colours)
            elif src_dir is None:
                write_model_ply(dst, m.vertices, m.faces)
            else:
                src = src_dir / dst.name if (src_dir / dst.name).is_file() else models_dir / dst.name
                copy_file(src, dst)
                for name in _texture_files(src):  # a textured model's images travel with it
                    if (src.parent / name).is_file() and not (dst.parent / name).exists():
                        copy_file(src.parent / name, dst.parent / name)
        info_file = None if src_dir is None else src_dir / "models_info.json"
        ids = {str(m.obj_id) for m in models}
        if info_file is not None and info_file.is_file() and set(io.load_json(info_file)) == ids:
            copy_file(info_file, root / sub / "models_info.json")  # every model: the file as it is
        elif info_file is not None and info_file.is_file():  # some (obj_ids): their entries only
            info = io.load_json(info_file)
            write_json(root / sub / "models_info.json", {k: info[k] for k in info if k in ids})
        else:
            write_json(root / sub / "models_info.json", {str(m.obj_id): m.info for m in models})


def write_targets(root: Path, targets: list[dict]) -> None:
    """test_targets_bop19.json: one line, as BOP's."""
    write_json(root / "test_targets_bop19.json", targets, indent=None)


def write_image_targets(root: Path, images: list[tuple[int, int]]) -> None:
    """test_targets_bop24.json (6D detection): the (scene_id, im_id) images, one line, as BOP's."""
    entries = [{"im_id": im_id, "scene_id": scene_id} for scene_id, im_id in images]
    write_json(root / "test_targets_bop24.json", entries, indent=None)


def replace_dir(new: Path, out: Path) -> None:
    """Move the finished folder ``new`` to ``out``, replacing an existing ``out`` only at the last moment."""
    if out.is_dir() and any(out.iterdir()):
        trash = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, trash)
        os.replace(new, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        if out.is_dir():
            out.rmdir()
        os.replace(new, out)
