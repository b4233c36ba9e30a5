"""A tiny BOP dataset rendered with DepthRenderer, with one instance for every prepare skip rule.

Used by tests/test_data_prepare.py and tests/test_cli_prepare.py. Two boxes with an off-centre knob (obj 1,
obj 2) at 320×240. What each instance is meant to give is listed in EXPECTED.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from posereg.bop.images import write_depth, write_mask
from posereg.bop.models import write_model_ply
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import euler_zyx

W, H = 320, 240
K = np.array([[286.2, 0.0, 160.3], [0.0, 286.8, 121.0], [0.0, 0.0, 1.0]])

# Kept and skipped counts by split (see the comments in make_tiny_dataset).
EXPECTED = {
    "train": {
        "kept": 3,
        "skipped": {
            "unknown_obj_id": 1,
            "px_count_valid": 1,
            "visib_fract": 1,
            "missing_mask": 1,
            "empty_mask": 1,
        },
    },
    "test": {
        "kept": 2,
        "skipped": {"image_missing": 2, "no_gt": 1, "bad_depth": 2, "bad_mask": 1, "few_points": 1},
    },
}


def meshes() -> dict[int, trimesh.Trimesh]:
    """obj 1 and obj 2: boxes of different sizes, each with a knob so that neither is symmetric."""
    out = {}
    for obj_id, (size, knob) in {
        1: ((120.0, 90.0, 60.0), (35.0, 25.0, 40.0)),
        2: ((100.0, 70.0, 50.0), (-30, 20, 35)),
    }.items():
        box = trimesh.creation.box(size)
        k = trimesh.creation.box((20.0, 20.0, 20.0))
        k.apply_translation(knob)
        out[obj_id] = trimesh.util.concatenate([box, k])
    return out


def _pose(z: float, x: float = 0.0, y: float = 0.0, angles=(0.4, -0.3, 0.2)) -> tuple[np.ndarray, np.ndarray]:
    return euler_zyx(*angles), np.array([x, y, z])


def _gt_entry(obj_id: int, R: np.ndarray, t: np.ndarray) -> dict:
    return {"obj_id": obj_id, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist()}


def _write_image(
    scene: Path, im_id: int, objs: list[tuple[int, tuple]], depth_scale: float
) -> tuple[list, list]:
    """Render one image; write depth, mask, mask_visib; return its scene_gt and scene_gt_info entries."""
    ms = meshes()
    r = DepthRenderer(K, W, H)
    known = [(o, p) for o, p in objs if o in ms]
    depth, label = r.render([(ms[o].vertices, ms[o].faces) for o, _ in known], [p for _, p in known])
    write_depth(scene / "depth" / f"{im_id:06d}.png", depth, depth_scale)
    gts, infos, j = [], [], 0
    for k, (o, (R, t)) in enumerate(objs):
        gts.append(_gt_entry(o, R, t))
        if o in ms:
            full, _ = r.render([(ms[o].vertices, ms[o].faces)], [(R, t)])
            mask, visib = full > 0, label == j
            j += 1
        else:  # an object without a model: a plausible square mask
            mask = np.zeros((H, W), bool)
            mask[10:60, 10:60] = True
            visib = mask
        write_mask(scene / "mask" / f"{im_id:06d}_{k:06d}.png", mask)
        write_mask(scene / "mask_visib" / f"{im_id:06d}_{k:06d}.png", visib)
        n_all, n_visib = int(mask.sum()), int(visib.sum())
        infos.append(
            {
                "bbox_obj": [0, 0, 1, 1],
                "bbox_visib": [0, 0, 1, 1],
                "px_count_all": n_all,
                "px_count_valid": int((mask & (depth > 0)).sum()),
                "px_count_visib": n_visib,
                "visib_fract": n_visib / max(n_all, 1),
            }
        )
    return gts, infos


def _write_scene(scene: Path, images: dict[int, list], depth_scale: float) -> None:
    gt, info, cam = {}, {}, {}
    for im_id, objs in images.items():
        gt[str(im_id)], info[str(im_id)] = _write_image(scene, im_id, objs, depth_scale)
        cam[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": depth_scale}
    write_json(scene / "scene_gt.json", gt)
    write_json(scene / "scene_gt_info.json", info)
    write_json(scene / "scene_camera.json", cam)


def write_models(root: Path, obj_ids=(1, 2)) -> None:
    info = {}
    for o, m in meshes().items():
        if o in obj_ids:
            write_model_ply(root / "models" / f"obj_{o:06d}.ply", m.vertices, m.faces)
            info[str(o)] = {"diameter": float(np.linalg.norm(m.extents))}
    write_json(root / "models" / "models_info.json", info)


def make_tiny_dataset(root: Path, splits=("train", "test")) -> Path:
    """Write the dataset at ``root`` and return it."""
    write_models(root)
    if "train" in splits:  # depth in 0.1 mm units, as YCB-V
        scene = root / "train" / "000000"
        _write_scene(
            scene,
            {
                0: [(1, _pose(450, x=-70)), (2, _pose(500, x=70, angles=(1.0, 0.5, -0.6)))],  # both kept
                1: [(1, _pose(420)), (2, _pose(480, x=50, y=5))],  # obj 2 mostly behind obj 1: visib_fract
                2: [(1, _pose(1900)), (9, _pose(600))],  # obj 1 tiny: px_count_valid; obj 9: unknown_obj_id
                3: [(1, _pose(450, x=-70)), (2, _pose(500, x=70))],  # mask deleted: missing; emptied: empty
            },
            depth_scale=0.1,
        )
        (scene / "mask_visib" / "000003_000000.png").unlink()
        write_mask(scene / "mask_visib" / "000003_000001.png", np.zeros((H, W), bool))
    if "test" in splits:
        scene = root / "test" / "000000"
        _write_scene(
            scene,
            {
                0: [(1, _pose(450, x=-70)), (2, _pose(500, x=70)), (1, _pose(650, y=-60))],  # obj 1 ×2 kept
                1: [(1, _pose(450)), (2, _pose(500, x=90))],  # depth zeroed below: bad_depth ×2
                2: [(1, _pose(450, x=-70)), (2, _pose(500, x=70))],  # bad_mask, few_points
            },
            depth_scale=1.0,
        )
        write_depth(scene / "depth" / "000001.png", np.zeros((H, W), np.float32))
        write_mask(scene / "mask_visib" / "000002_000000.png", np.ones((H // 2, W // 2), bool))
        off = np.zeros((H, W), bool)
        off[:20, :20] = True  # a corner with no depth
        write_mask(scene / "mask_visib" / "000002_000001.png", off)
        targets = [
            (0, 0, 1, 2),
            (0, 1, 1, 1),
            (0, 1, 2, 1),
            (0, 2, 1, 1),
            (0, 2, 2, 1),
        ]  # obj 2 of im 0 not listed
        targets += [(0, 0, 7, 1)]  # no_gt
        targets += [(0, 5, 1, 1), (3, 0, 1, 1)]  # image_missing: an image and a scene that do not exist
        write_json(
            root / "test_targets_bop19.json",
            [{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": n} for s, i, o, n in targets],
        )
    return root
