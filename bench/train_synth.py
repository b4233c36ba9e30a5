"""Train the `cpu` preset (MN or the --norm batch ablation) on a synthetic cache, capped in wall time.

    python bench/train_synth.py --cache work/synth_cache/train --out work/runs/cpu-mn --norm mn --minutes 30

``--threads`` pins torch's intra-op threads: on 2 cores shared with other jobs, 1 thread per run is faster
than 2 (oversubscription), and two runs (MN and batch) then train side by side under equal conditions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from posereg.data.augment import RotationSchedule
from posereg.data.cache import load_cache
from posereg.training import make_config, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--norm", default="mn", choices=("mn", "batch"))
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init", type=Path, default=None, help="fine-tune from this checkpoint's weights")
    ap.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    ap.add_argument("--iterations", type=int, default=None, help="override the preset (extends --resume)")
    ap.add_argument("--nll-balance", type=float, default=None, help="weight of matched pairs in the NLL")
    ap.add_argument(
        "--rotation", default=None, metavar="START,END,RAMP", help="relative-rotation curriculum override"
    )
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cache = load_cache(a.cache)
    config = make_config(
        a.preset, norm=a.norm, seed=a.seed, iterations=a.iterations, nll_balance=a.nll_balance, lr=a.lr
    )
    if a.rotation:
        start, end, ramp = (float(v) for v in a.rotation.split(","))
        config = dataclasses.replace(config, rotation=RotationSchedule(start, end, int(ramp)))
    t0 = time.time()

    def report(d: dict) -> None:
        if d["step"] % 50 == 0 or d["val"] and d["val"]["step"] == d["step"]:
            v = d["val"] if d["val"] and d["val"]["step"] == d["step"] else None
            extra = f" val {json.dumps({k: round(x, 3) for k, x in v.items()})}" if v else ""
            print(f"[{time.time() - t0:6.0f}s] step {d['step']} loss {d['loss']}{extra}", flush=True)

    r = train(
        cache,
        config,
        a.out,
        device="cpu",
        resume=a.resume,
        init=a.init,
        max_seconds=a.minutes * 60,
        callback=report,
    )
    cpu = time.process_time()
    print(
        json.dumps(
            {
                "step": r.step,
                "samples_per_s": r.samples_per_s,
                "wall_s": r.seconds,
                "cpu_s": cpu,
                "best": r.best,
            }
        )
    )


if __name__ == "__main__":
    main()
