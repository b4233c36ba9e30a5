"""Match Normalization ablation on a `posereg prepare synth` dataset (paper Table 5, issue #3's check).

Scores `cpu`-preset checkpoints (e.g. DCP-MN and its ``--norm batch`` twin, trained the same way) on a
held-out split of a BOP dataset with full-range rotations: rotation recall at 5/10/20°, BOP19 AR, and the
predicted / true-inlier matches per instance (< 20 mm after the GT pose), each with and without ICP, through
the same export + evaluate path as ``posereg bop-export`` and ``posereg evaluate``.

    python -m bench.norm_ablation --root work/ps3/synth --split test \\
        --checkpoint dcp-mn=work/ps3/run-mn/best.pt --checkpoint dcp-bn=work/ps3/run-batch/best.pt \\
        --max-images 160 --out work/ps3/ablation.md
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench.inputs import TestSet
from bench.methods import run_method
from bench.report import COLS, machine, table
from posereg.bop import BopDataset
from posereg.fsutil import atomic_write


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="BOP dataset (prepare synth --out)")
    ap.add_argument("--dataset", default="synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--checkpoint", action="append", default=[], help="NAME=PATH (repeat)")
    ap.add_argument("--baseline", action="append", default=[], help="a classical row too, e.g. ransac+icp")
    ap.add_argument("--max-images", type=int, default=None, help="at most N test images, evenly spread")
    ap.add_argument("--work", type=Path, default=Path("work/norm_ablation"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="markdown table")
    args = ap.parse_args(argv)

    ckpts = {}
    for item in args.checkpoint:
        name, _, path = item.partition("=")
        if not path or not Path(path).is_file():
            raise SystemExit(f"--checkpoint {item!r}: expected NAME=PATH to an existing file")
        ckpts[name] = Path(path)
    ds = BopDataset(args.root, args.dataset)
    keys = sorted({(t.scene_id, t.im_id) for t in ds.targets(args.split)})
    if args.max_images and len(keys) > args.max_images:
        step = len(keys) / args.max_images
        keys = [keys[int(i * step)] for i in range(args.max_images)]
    ts = TestSet(f"{args.dataset} {args.split}", ds, args.split, False, set(keys))
    t0 = time.perf_counter()
    rows = []
    for name in [*args.baseline, *(n for c in ckpts for n in (c, f"{c}+icp"))]:
        row = run_method(name, ts, ckpts, args.work, args.seed)
        if row is not None:
            rows.append(row)
    n = rows[0].n_targets if rows else 0
    text = "\n".join(
        [
            f"`python -m bench.norm_ablation --root {args.root} --split {args.split} "
            + " ".join(f"--checkpoint {c}" for c in args.checkpoint)
            + (f" --max-images {args.max_images}" if args.max_images else "")
            + "`",
            "",
            f"{n} targets of {len(keys)} images; 24 rotation hypotheses; {machine()}; "
            f"{(time.perf_counter() - t0) / 60:.1f} min. Columns: {', '.join(c for _, c in COLS)}.",
            "",
            table(rows),
            "",
        ]
    )
    with atomic_write(args.out) as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
