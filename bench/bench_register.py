"""One-shot speed: a whole ``posereg register`` call, cold and warm, against ``bop-export``'s per instance.

    python bench/bench_register.py [--root ../shared/data/lmo-real/lmo] [--runs 5]

Cold: a fresh per-model cache folder every run (what a first call on a new model pays). Warm: the same
folder again (a second call on the same model). Every run is a new process, so imports count too. The
in-pipeline time is the total the command prints (target cloud + method + ICP); ``bop-export`` of the same
method on the same image gives the per-instance median a batch run reaches. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LMO = ROOT.parent / "shared" / "data" / "lmo-real" / "lmo"
METHOD = ["--method", "icp", "--hypotheses", "24", "--icp"]


def _posereg(*args: str, env: dict | None = None) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "posereg", *args], capture_output=True, text=True, env=env, cwd=ROOT
    )
    if r.returncode != 0:
        raise SystemExit(f"posereg {' '.join(args[:2])} failed: {r.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - t0, r


def main(argv: list[str] | None = None) -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=LMO)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        print(f"(skipped: {args.root} is absent)")
        return 0
    scene = args.root / "test" / "000002"
    frame = [
        str(scene / "depth" / "000003.png"),
        str(scene / "mask_visib" / "000003_000000.png"),
        str(args.root / "models" / "obj_000001.ply"),
        "--camera",
        f"{scene / 'scene_camera.json'}:3",
        *METHOD,
    ]
    work = Path(tempfile.mkdtemp(prefix="bench-register-"))
    env = dict(os.environ)
    rows: dict[str, tuple[list[float], list[float]]] = {"cold": ([], []), "warm": ([], [])}
    warm_dir = work / "warm"
    _posereg("register", *frame, "--cache-dir", str(warm_dir), "--out", str(work / "p.json"), env=env)
    for i in range(args.runs):  # alternate, so a slow spell of the machine falls on both
        for kind in ("cold", "warm"):
            cache = work / f"cold{i}" if kind == "cold" else warm_dir
            out = work / f"{kind}{i}.json"
            wall, _ = _posereg("register", *frame, "--cache-dir", str(cache), "--out", str(out), env=env)
            rows[kind][0].append(wall)
            rows[kind][1].append(sum(json.loads(out.read_text())["timings_s"].values()))
    helps = [_posereg("--help", env=env)[0] for _ in range(args.runs)]
    env_export = {**env, "POSEREG_CACHE_DIR": str(warm_dir)}
    per_instance, rows_written = [], 0
    for i in range(args.runs):
        csv, summary = work / f"export{i}.csv", work / f"export{i}.json"
        _posereg(
            "bop-export",
            "--root",
            str(args.root),
            "--dataset",
            "lmo",
            "--all",
            "--out",
            str(csv),
            "--json",
            str(summary),
            *METHOD,
            env=env_export,
        )
        figures = json.loads(summary.read_text())
        rows_written = int(figures["rows"])  # the instances exported (the same every run)
        total = figures["median_ms"].get("total")
        if total is not None:
            per_instance.append(total / 1000.0)  # median ms per instance, target cloud + method + ICP
    shutil.rmtree(work, ignore_errors=True)
    med = statistics.median
    export_s = med(per_instance) if per_instance else float("nan")
    print(f"| call | wall s (median of {args.runs}) | in-pipeline ms | ÷ bop-export per instance |")
    print("|---|---:|---:|---:|")
    for kind in ("cold", "warm"):
        walls, inner = rows[kind]
        ratio = med(inner) / export_s
        print(f"| `register` {kind} | {med(walls):.2f} | {1000 * med(inner):.0f} | {ratio:.2f} |")
    where = f"{rows_written} {args.root.name} instances, warm cache"
    print(f"| `bop-export` ({where}) per instance | – | {1000 * export_s:.0f} | 1.00 |")
    print(f"| `posereg --help` | {med(helps):.2f} | – | – |")
    print()
    print(
        f"Method: `{' '.join(METHOD)}` on {args.root.name} scene 2 image 3: obj 1 (register), all "
        f"{rows_written} instances of the split (export)."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
