"""Inputs for a 6D detection run on a split with GT: its images as a bop24 targets file, and detections
made from the GT masks with misses and false positives (docs/EXPERIMENTS.md, session 20).

    python -m bench.detection_task ROOT --targets-out T.json --out DETS.json [--miss 0.15] [--false 0.2]

Every GT instance with a visible pixel (and a mask file) is missed with probability ``miss``, else
detected with its mask_visib at a score from [0.5, 1]; with probability ``false`` its mask is also
reported as another object at a score from [0.1, 0.7]. Draws from one generator (``--seed``) in
scene, image, GT order.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from posereg import outputs
from posereg.bop.dataset import BopDataset
from posereg.bop.detections import rle_encode
from posereg.bop.images import read_mask
from posereg.fsutil import write_json


def _det(scene_id: int, im_id: int, obj_id: int, score: float, seg: dict) -> dict:
    """One entry of a BOP detections file (bbox and time placeholders)."""
    return {
        "scene_id": scene_id,
        "image_id": im_id,
        "category_id": obj_id,
        "score": score,
        "bbox": [0, 0, 1, 1],
        "time": 0.1,
        "segmentation": seg,
    }


def make(ds: BopDataset, split: str, miss: float, false: float, seed: int) -> tuple[list[dict], list[dict]]:
    """(bop24 targets, detections) of ``split``: see the module docstring."""
    rng = np.random.default_rng(seed)
    targets, dets = [], []
    for sid in ds.scene_ids(split):
        gts, cams = ds.scene_gt(split, sid), ds.scene_camera(split, sid)
        infos = ds.scene_gt_info(split, sid) or {}
        for im in sorted(gts):
            targets.append({"scene_id": sid, "im_id": im})
            w, h = (
                int(cams[im].width or ds.preset.image_size[0]),
                int(cams[im].height or ds.preset.image_size[1]),
            )
            for gi, g in enumerate(gts[im]):
                path = ds.mask_path(split, sid, im, gi)
                if (im in infos and infos[im][gi].visib_fract <= 0) or not path.is_file():
                    continue  # nothing to see, or no mask to detect it by
                seg = rle_encode(read_mask(path, (h, w)))
                if rng.random() >= miss:
                    dets.append(_det(sid, im, g.obj_id, float(rng.uniform(0.5, 1.0)), seg))
                if rng.random() < false:
                    other = int(rng.choice([o for o in ds.obj_ids if o != g.obj_id]))
                    dets.append(_det(sid, im, other, float(rng.uniform(0.1, 0.7)), seg))
    return targets, dets


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--dataset", default=None)
    p.add_argument("--split", default=None)
    p.add_argument("--targets-out", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--miss", type=float, default=0.15)
    p.add_argument("--false", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=20)
    a = p.parse_args(argv)
    outputs.check(
        [("ROOT", a.root)], [outputs.file("--targets-out", a.targets_out), outputs.file("--out", a.out)]
    )
    ds = BopDataset(a.root, a.dataset)
    targets, dets = make(ds, a.split or ds.preset.test_split, a.miss, a.false, a.seed)
    write_json(a.targets_out, targets)
    write_json(a.out, dets)
    print(f"{len(targets)} images → {a.targets_out}; {len(dets)} detections → {a.out}")


if __name__ == "__main__":
    main()
