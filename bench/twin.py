"""Rendered twins of a real BOP split: how much of a method's error is the sensor, how much the method?

    python -m bench.twin --root ../shared/data/ycbv-real/ycbv --split train_real --out work/twin-ycbv.md
        [--methods net,net+icp,icp24+icp] [--checkpoint CKPT] [--variants real,clean,noisy] [--work work/twin]

In every image, the annotated objects are ray-cast at their GT poses in the image's camera and laid over its
real depth (the background stays real): ``clean`` is that render with the rendered visible masks; ``noisy``
is the training pairs' sensor model on the composite, its masks misaligned as theirs are; ``real`` is the
split unchanged. Every method runs on every variant and every estimate is scored against the real root
(VSD sees the real depth), paired over images against ``real``: the table says what a perfect sensor would
give and whether the sensor model is as hard as the real sensor.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from posereg.bop.dataset import BopDataset
from posereg.bop.images import write_depth, write_mask
from posereg.bop.results import read_results
from posereg.fsutil import atomic_write
from posereg.geometry.render import DepthRenderer
from posereg.metrics import evaluate
from posereg.metrics.bootstrap import ar_difference
from posereg.metrics.evaluate import Scores
from posereg.synth.noise import SensorNoise, apply_sensor_noise, misalign_mask
from posereg.weights import shipped_checkpoint

VARIANTS = ("real", "clean", "noisy")
METHODS = ("net", "net+icp", "icp24+icp")  # the network alone, DCP-MN+ICP, the hypotheses without it


def twin_image(
    real_mm: np.ndarray,
    K: np.ndarray,
    meshes: list[tuple[np.ndarray, np.ndarray]],
    poses: list[tuple[np.ndarray, np.ndarray]],
    variant: str,
    rng: np.random.Generator,
    noise: SensorNoise = SensorNoise(),
) -> tuple[np.ndarray, list[np.ndarray]]:
    """One image's twin: depth (H, W) mm and a visible mask (H, W) per GT instance, in ``poses``' order.

    The objects' pixels come from the render (``noisy``: through the sensor model, the background in the
    composite so edges jump as they do in the image); every other pixel is ``real_mm``."""
    H, W = real_mm.shape
    rendered, label, normals = DepthRenderer(K, W, H).render_normals(meshes, poses)  # (H, W) ×2, (H, W, 3)
    on_object = label >= 0
    composite = np.where(on_object, rendered, real_mm)  # (H, W)
    visible = [label == k for k in range(len(meshes))]
    if variant == "clean":
        return composite.astype(np.float32), visible
    if variant != "noisy":
        raise ValueError(f"unknown twin variant {variant!r}")
    normals = np.where(on_object[..., None], normals, 0.0)  # the background's incidence is not known: θ = 0
    measured = apply_sensor_noise(composite, normals, K, rng, noise)
    masks = [misalign_mask(m, rng, noise.mask_shift_px, noise.mask_morph_px) for m in visible]
    return np.where(on_object, measured, real_mm).astype(np.float32), masks


def _link(target: Path, link: Path) -> None:
    """``link`` → ``target``, replacing an older link (a twin rebuilt from another root)."""
    if link.is_symlink():
        link.unlink()
    if not link.exists():
        os.symlink(target, link)


def write_twin(dataset: BopDataset, split: str, out: Path, variant: str, seed: int = 0) -> Path:
    """A BOP root at ``out`` for ``variant`` of ``split``: twin depth and mask_visib written, everything
    else (models, scene JSONs, targets) linked to ``dataset``. Returns the root."""
    src = dataset.root.resolve()
    out.mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():  # models, models_eval, test_targets_bop19.json, camera.json, ...
        if entry.name != split:
            _link(entry, out / entry.name)
    models = {}
    rng = np.random.default_rng([seed, 7])
    for sid in dataset.scene_ids(split):
        scene_in, scene_out = dataset.scene_dir(split, sid).resolve(), out / split / f"{sid:06d}"
        for sub in ("depth", "mask_visib"):
            (scene_out / sub).mkdir(parents=True, exist_ok=True)
        for entry in scene_in.iterdir():
            if entry.name not in ("depth", "mask_visib"):
                _link(entry, scene_out / entry.name)
        gts = dataset.scene_gt(split, sid)
        for im_id, camera in sorted(dataset.scene_camera(split, sid).items()):
            gt = gts.get(im_id, [])
            for g in gt:
                if g.obj_id not in models:
                    models[g.obj_id] = dataset.model(g.obj_id)
            real = dataset.depth(split, sid, im_id, camera)
            meshes = [(models[g.obj_id].vertices, models[g.obj_id].faces) for g in gt]
            depth, masks = twin_image(real, camera.K, meshes, [(g.R, g.t) for g in gt], variant, rng)
            write_depth(scene_out / "depth" / f"{im_id:06d}.png", depth, camera.depth_scale)
            for k, m in enumerate(masks):
                write_mask(scene_out / "mask_visib" / f"{im_id:06d}_{k:06d}.png", m)
    return out


def method_for(name: str, checkpoint: Path):
    """A row of the table: the network alone, DCP-MN+ICP, or ICP from the 24 hypotheses with no network."""
    from posereg.methods.registry import make_method

    if name == "icp24+icp":
        return make_method("icp+icp", hypotheses=24, seed=0)
    return make_method(str(checkpoint), icp="point" if name.endswith("+icp") else None, hypotheses=24, seed=0)


def main(argv: list[str] | None = None) -> int:
    from posereg.export import export_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("../shared/data/ycbv-real/ycbv"))
    ap.add_argument("--split", default="train_real")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped DCP-MN weights")
    ap.add_argument("--work", type=Path, default=Path("work/twin"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.root.is_dir():
        print(f"{args.root}: no such BOP root", file=sys.stderr)
        return 1
    checkpoint = args.checkpoint or shipped_checkpoint("dcp-mn")
    real = BopDataset(args.root)
    methods, variants = args.methods.split(","), args.variants.split(",")
    unknown = [m for m in methods if m not in METHODS] + [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"unknown {unknown[0]!r}: methods are {METHODS}, variants {VARIANTS}", file=sys.stderr)
        return 1
    if checkpoint is None and any(m != "icp24+icp" for m in methods):
        print("no shipped DCP-MN weights here: give --checkpoint", file=sys.stderr)
        return 1
    if "real" not in variants:
        variants = ["real", *variants]  # the pairing's reference
    scores: dict[tuple[str, str], Scores] = {}
    results = args.work / "results" / f"{real.name}-{args.split}"
    results.mkdir(parents=True, exist_ok=True)
    for variant in variants:
        root = args.root if variant == "real" else args.work / variant / args.root.name
        if variant != "real":
            t0 = time.perf_counter()
            write_twin(real, args.split, root, variant)
            print(f"{variant}: twin written in {time.perf_counter() - t0:.0f} s", flush=True)
        dataset = BopDataset(root, real.name)
        for name in methods:
            csv = results / f"{variant}_{name.replace('+', '-')}.csv"
            if csv.exists():
                csv.unlink()
            export_dataset(dataset, args.split, method_for(name, checkpoint), csv, seed=0)
            scores[variant, name] = evaluate(read_results(csv), real, args.split, method=f"{variant} {name}")
            print(f"{variant} {name}: AR {scores[variant, name].overall['ar']:.3f}", flush=True)
    lines = [
        f"{real.name} / {args.split}, {scores['real', methods[0]].n_targets} targets; "
        f"network: {checkpoint.name if checkpoint else '–'}; every estimate scored against the real root, "
        "differences paired over images against `real`.",
        "",
        "| method | " + " | ".join(variants) + " |",
        "|---|" + "---|" * len(variants),
    ]
    for name in methods:
        cells = []
        for variant in variants:
            s = scores[variant, name]
            cell = f"{s.overall['ar']:.3f}"
            if variant != "real":
                d = ar_difference(s, scores["real", name])
                cell += f" ({d.signed()})" if d.n_images > 1 else f" ({d.value:+.3f}, one image)"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(args.out) as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
