"""A small synthetic BOP dataset for the metrics tests: one box object, three instances per image.

Instance 2 of every image is barely visible (visib_fract 0.05), so it is never a target. ``depth=True``
also writes depth images rendered from the GT (so VSD can run); otherwise the split has no depth/ folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from posereg.bop.dataset import BopDataset
from posereg.bop.images import write_depth
from posereg.bop.models import write_model_ply
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1.0]])
POSITIONS = ([-80.0, 0, 600.0], [80.0, 0, 600.0], [0.0, 150, 700.0])


def synthetic_dataset(root: Path, n_images: int = 2, depth: bool = False) -> BopDataset:
    box = trimesh.creation.box(extents=(60, 40, 20))
    write_model_ply(root / "models" / "obj_000001.ply", box.vertices, box.faces)
    write_json(root / "models" / "models_info.json", {"1": {"diameter": float(np.linalg.norm(box.extents))}})
    scene = root / "test" / "000000"
    gt, cam, info = {}, {}, {}
    for im in range(n_images):
        ts = [np.array(p) + [0, 0, im] for p in POSITIONS]
        gt[str(im)] = [
            {"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": t.tolist()} for t in ts
        ]
        cam[str(im)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
        info[str(im)] = [
            {"px_count_valid": 100, "px_count_visib": 100, "visib_fract": v} for v in (0.9, 0.8, 0.05)
        ]
        if depth:
            d, _ = DepthRenderer(K, 640, 480).render(
                [(box.vertices, box.faces)] * 3, [(np.eye(3), t) for t in ts]
            )
            write_depth(scene / "depth" / f"{im:06d}.png", d)
    write_json(scene / "scene_gt.json", gt)
    write_json(scene / "scene_camera.json", cam)
    write_json(scene / "scene_gt_info.json", info)
    write_json(
        root / "test_targets_bop19.json",
        [{"scene_id": 0, "im_id": im, "obj_id": 1, "inst_count": 2} for im in range(n_images)],
    )
    return BopDataset(root, "synth")
