"""The benchmark: one command that trains, exports and evaluates every method on the same inputs.

    python -m bench.run [--quick] [--out BENCHMARKS.md] [--work work/bench] [--reuse]

1. Data: a synthetic BOP dataset (train, held-out test) from ../shared/data's 8 LM-O and 21 YCB-V models
   (without them: procedural objects, and no real tables).
2. Training: DCP-MN, its ablations (``--norm batch``, ``--loss svd``; each pair at one budget), the IDAMs.
3. Per test set (real LM-O, real YCB-V, synthetic): every row on the same target clouds, BOP19 scores, mAP,
   ADD, median ms, matches for the learned methods; PPF+ICP too (slow, but not too slow to run everywhere).
4. BENCHMARKS.md: tables, command, date, commit, machine, targets met; its ``<!-- reading -->`` part kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from bench.inputs import (
    TestSet,
    make_cache,
    make_clutter,
    make_synth,
    merged_models,
    test_sets,
    ycbv_symmetries,
)
from bench.methods import Row, fmt, rescore, run_method
from bench.modes import (
    ABLATION_ROWS,
    CLASSICAL_ROWS,
    INLIER_MM,
    LEARNED_ROWS,
    MODES,
    NETWORKS,
    NO_NETWORK_ROW,
    PROCEDURAL,
    ROOT,
    SHIPPED,
    Mode,
    Network,
    log,
    networks,
    steps,
)
from bench.report import COLS, commit, machine, table, write_report
from bench.targets import targets_met
from bench.training import train_networks
from posereg.methods.registry import CLASSICAL

__all__ = [  # the benchmark's names, importable from here as before the split (tests, bench scripts)
    "ABLATION_ROWS",
    "CLASSICAL_ROWS",
    "COLS",
    "INLIER_MM",
    "LEARNED_ROWS",
    "MODES",
    "NETWORKS",
    "NO_NETWORK_ROW",
    "PROCEDURAL",
    "ROOT",
    "SHIPPED",
    "Mode",
    "Network",
    "Row",
    "TestSet",
    "commit",
    "fmt",
    "machine",
    "main",
    "make_cache",
    "make_clutter",
    "make_synth",
    "merged_models",
    "networks",
    "run_method",
    "steps",
    "table",
    "targets_met",
    "test_sets",
    "train_networks",
    "write_report",
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="≤ 15 min on 2 cores: fewer images and steps")
    ap.add_argument("--mode", choices=sorted(MODES), default=None, help="overrides --quick")
    ap.add_argument("--out", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default work/bench[-quick])")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=2, help="networks trained at once (one thread each)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: 1 per core)")
    ap.add_argument("--networks", default=",".join(n.name for n in NETWORKS), help="comma-separated subset")
    ap.add_argument(
        "--checkpoint", action="append", default=[], metavar="NAME=PATH", help="reuse a checkpoint"
    )
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    mode = MODES[args.mode or ("quick" if args.quick else "full")]
    work = args.work or ROOT / "work" / ("bench" if mode.name == "full" else f"bench-{mode.name}")
    work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads or max(1, os.cpu_count() or 1))

    synth = make_synth(work, mode, args.seed)
    wanted = set(args.networks.split(","))
    given = dict(c.split("=", 1) for c in args.checkpoint)
    ckpts: dict[str, Path] = {k: Path(v) for k, v in given.items()}
    from posereg.weights import shipped_checkpoint

    shipped = shipped_checkpoint("dcp-mn")
    if shipped is not None:
        ckpts.setdefault(SHIPPED, shipped)
    train_info: dict[str, dict] = {}
    for name, path in ckpts.items():  # a given checkpoint's own training summary, when it lies beside it
        summary = path.parent / "summary.json"
        if summary.is_file():
            train_info[name] = json.loads(summary.read_text())
    nets = [n for n in networks(mode) if n.name in wanted and n.name not in ckpts]
    if nets:
        cache = make_cache(work, synth, args.seed)
        for name, (best, summary) in train_networks(
            nets, cache, work, mode, args.seed, args.parallel
        ).items():
            ckpts[name], train_info[name] = best, summary

    tables: dict[str, list[Row]] = {}
    annotated: dict[str, list[Row]] = {}
    timing: dict[str, float | None] = {}
    classical = set(CLASSICAL)
    names = [n for n in (*CLASSICAL_ROWS, *LEARNED_ROWS) if n.removesuffix("+icp") in classical | set(ckpts)]
    names.insert(names.index("ppf+icp") + 1, NO_NETWORK_ROW)
    sets = test_sets(work, synth, mode)
    for ts in sets:
        log(f"test set {ts.name}")
        rows = []
        for name in names:
            row = run_method(name, ts, ckpts, work, args.seed)
            rows.append(row)
            if ts.dataset.name == "ycbv":
                timing[name] = row.ms_per_instance
        tables[ts.name] = rows
        sym = ycbv_symmetries(work) if ts.dataset.name == "ycbv" else None
        if sym is not None:  # the same estimates, scored as if the models carried BOP's annotations
            annotated[ts.name] = [rescore(r, ts, sym) for r in rows]
    ablation: list[Row] = []
    log("ablations")
    held_out = next(ts for ts in sets if ts.name.startswith("Synthetic (held-out"))
    synthetic = {r.method: r for r in tables.get(held_out.name, [])}
    for name in ABLATION_ROWS:
        if name in synthetic:  # the same run's row of the synthetic table
            ablation.append(synthetic[name])
            continue
        if name.removesuffix("+icp") in ckpts:
            ablation.append(run_method(name, held_out, ckpts, work, args.seed))
    argv = sys.argv[1:] if argv is None else argv
    make = {
        ("--out", "BENCHMARKS.md"): "make bench",
        ("--quick", "--out", "work/BENCHMARKS.quick.md"): "make bench-quick",
    }
    cmd = make.get(tuple(argv)) or " ".join(["python -m bench.run", *argv])
    write_report(args.out, cmd, mode, tables, ablation, train_info, timing, t0, ckpts, annotated)
    log(f"wrote {args.out} in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
