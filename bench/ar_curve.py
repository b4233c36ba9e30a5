"""The network alone's AR against training hours: every snapshot of a run scored on the bench's real sets.

    python -m bench.ar_curve RUN_DIR [RUN_DIR ...] --out docs/ar-curve.png [--sets ycbv,lmo] [--x steps]

RUN_DIR/snapshots/*.pt (``train --snapshot-every N``) and best.pt run as the bench's network-alone row (24
hypotheses, the refinement passes, no ICP) on the test sets of ``--work`` (eval mode; its synthetic sets are
made there once) → a PNG, one panel per set, and OUT.md beside it. Scores are cached in OUT.json by the
checkpoint's content and step, the set and the code's version, so a rerun scores only new snapshots.
Hours: ``bench/plot_training.py``'s count from metrics.jsonl (training time at the logged throughput, which
a loaded machine lowers).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import sys
from pathlib import Path

import torch

from bench.inputs import TestSet, code_version, make_synth, test_sets
from bench.methods import run_method
from bench.modes import MODES
from bench.plot_training import hours_at, rows
from posereg.fsutil import atomic_write, write_json
from posereg.training import read_checkpoint
from posereg.weights import shipped_checkpoint

SETS = {"ycbv": "YCB-V (real)", "lmo": "LM-O (real, 1 frame)", "synth": "Synthetic", "clutter": "Clutter"}
TARGETS = {"YCB-V (real)": 0.45, "LM-O (real, 1 frame)": 0.60}  # issue #20's network-alone targets


@functools.cache
def step_of(ckpt: Path) -> int:
    """The step a checkpoint holds (each file is read once per process)."""
    return int(read_checkpoint(ckpt)["step"])


def checkpoints(run: Path) -> list[Path]:
    """The run's snapshots in the order of the steps they hold, then best.pt."""
    snaps = sorted((run / "snapshots").glob("step-*.pt"), key=step_of)
    best = run / "best.pt"
    return snaps + ([best] if best.is_file() else [])


@functools.cache
def file_sha256(path: Path) -> str:
    """The file's content hash (a checkpoint rewritten in place under the same name and step differs)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def cache_key(ckpt: Path, ts: TestSet, code: str) -> str:
    """What an AR depends on: the checkpoint's content and step, the set (its data and images) and the code
    that runs and scores it."""
    images = None if ts.images is None else len(ts.images)
    where = [ts.name, str(ts.dataset.root), ts.split, images, _inputs_manifest(ts)]
    return json.dumps([file_sha256(ckpt), step_of(ckpt), *where, code])


def _inputs_manifest(ts: TestSet) -> dict | None:
    """The bench's manifest of a generated set (bench/inputs.py), None for a real one."""
    record = ts.dataset.root.with_name(f"{ts.dataset.root.name}.inputs.json")
    return json.loads(record.read_text()) if record.is_file() else None


def score(ckpt: Path, sets: list, work: Path, cache: dict, cache_path: Path) -> dict[str, float]:
    """AR of ``ckpt`` alone on each set, from ``cache`` when it holds :func:`cache_key`."""
    code = code_version("")  # the whole package: methods, pipeline, metrics
    out = {}
    for ts in sets:
        key = cache_key(ckpt, ts, code)
        if key not in cache:
            tag = f"{ckpt.parent.parent.name}-{ckpt.stem}" if ckpt.parent.name == "snapshots" else ckpt.stem
            row = run_method("net", ts, {"net": ckpt}, work / "ar-curve" / ckpt.parent.name / tag, 0)
            cache[key] = row.overall.get("ar")
            write_json(cache_path, cache)
        out[ts.name] = cache[key]
    return out


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sets", default="ycbv,lmo", help=f"comma-separated, of {', '.join(SETS)}")
    ap.add_argument("--work", type=Path, default=Path("work/bench-eval"))
    ap.add_argument(
        "--reference", default=None, help="a checkpoint drawn as a line (default: the shipped one)"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--x", choices=("hours", "steps"), default="hours", help="the plot's x axis")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    wanted = [SETS[s] for s in args.sets.split(",") if s in SETS]
    mode = MODES["eval"]
    sets = [
        ts
        for ts in test_sets(args.work, make_synth(args.work, mode, 0), mode)
        if ts.name.startswith(tuple(wanted))
    ]
    if not sets:
        print(f"none of the sets {args.sets} is available (is ../shared/data there?)", file=sys.stderr)
        return 1
    cache_path = args.out.with_suffix(".json")
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    curves: dict[str, list[tuple[int, float, dict]]] = {}
    for run in args.runs:
        _, log = rows(run)
        batch = json.loads((run / "config.json").read_text())["batch_size"]
        points = []
        for ckpt in checkpoints(run):
            step = step_of(ckpt)
            ar = score(ckpt, sets, args.work, cache, cache_path)
            points.append((step, hours_at(step, log, batch), ar, ckpt.name))
            print(f"{run.name} step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in ar.items()), flush=True)
        curves[run.name] = points
    reference = Path(args.reference) if args.reference else shipped_checkpoint("dcp-mn")
    ref = score(reference, sets, args.work, cache, cache_path) if reference else None
    fig, axes = plt.subplots(1, len(sets), figsize=(5 * len(sets), 3.8), squeeze=False)
    for ax, ts in zip(axes[0], sets, strict=True):
        for name, points in curves.items():
            snaps = [p for p in points if p[3] != "best.pt"]
            xs = [p[1] if args.x == "hours" else p[0] for p in snaps]
            ax.plot(xs, [p[2][ts.name] for p in snaps], "o-", label=name)
        if ref:
            ax.axhline(ref[ts.name], color="k", ls=":", label=f"shipped ({reference.name})")
        if ts.name in TARGETS:
            ax.axhline(TARGETS[ts.name], color="r", ls="--", label="target")
        ax.set(xlabel="training " + args.x, ylabel="AR, network alone", title=ts.name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    lines = ["| run | checkpoint | step | hours | " + " | ".join(ts.name for ts in sets) + " |"]
    lines.append("|---|---|---:|---:|" + "---|" * len(sets))
    for name, points in curves.items():
        for step, hours, ar, ck in points:
            lines.append(
                f"| {name} | {ck} | {step} | {hours:.2f} | "
                + " | ".join(f"{ar[t.name]:.3f}" for t in sets)
                + " |"
            )
    if ref:
        lines.append(
            f"| shipped | {reference.name} | – | – | " + " | ".join(f"{ref[t.name]:.3f}" for t in sets) + " |"
        )
    with atomic_write(args.out.with_suffix(".md")) as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
