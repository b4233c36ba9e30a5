"""Put a run's best weights into the package: ``posereg/weights/dcp-mn.pt`` and the record beside it.

    python -m bench.ship_weights RUN_DIR [--bench FIGURES.json] [--note TEXT]
    python -m bench.ship_weights --bench FIGURES.json      # the record's bench figures only (new code)

The checkpoint keeps what inference and ``train --init`` need (weights, model and training configs, step,
best validation metrics), not the optimizer or RNG states, so it is about a third of ``best.pt``.
``dcp-mn.json`` records the recipe, the data, steps and hours, the held-out and real-check figures at the
chosen step, and the bench figures (``--bench``: the JSON ``bench.run`` writes beside its report). Replace the
shipped file only when the bench says better: every replacement stays in the history.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import torch

from posereg.fsutil import atomic_write, write_json
from posereg.training.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "posereg" / "weights"
KEEP = ("format", "version", "model_config", "model_state", "train_config", "step", "best_metrics", "init")
MAX_BYTES = 10 * 1024 * 1024


def _hours(run: Path, step: int) -> float | None:
    """Training hours to ``step``, from the throughput logged in metrics.jsonl (bench/plot_training.py)."""
    from bench.plot_training import hours_at, rows

    _, log = rows(run)
    if not log:
        return None
    batch = json.loads((run / "config.json").read_text())["batch_size"]
    return hours_at(step, log, batch)


ROWS = ("dcp-mn-shipped", "dcp-mn-shipped+icp", "icp24+icp", "ppf+icp", "ransac+icp")
KEYS = ("ar", "vsd", "mssd", "mspd", "rot_10", "add_0.1d", "ms_per_instance", "n_targets")


def _bench_rows(figures: dict) -> dict:
    """The shipped weights' rows and their baselines from ``bench.run``'s JSON (FIGURES beside the report)."""
    out = {"commit": figures.get("commit"), "mode": figures.get("mode")}
    for table, rows in figures.get("tables", {}).items():
        out[table] = {m: {k: rows[m].get(k) for k in KEYS} for m in ROWS if m in rows}
    return out


def ship(run: Path, bench: dict | None, note: str, name: str = "dcp-mn") -> Path:
    ckpt = read_checkpoint(run / "best.pt")
    slim = {k: ckpt[k] for k in KEEP if k in ckpt}
    dst = WEIGHTS / f"{name}.pt"
    with atomic_write(dst, "wb") as f:
        torch.save(slim, f)
    size = dst.stat().st_size
    if size > MAX_BYTES:
        dst.unlink()
        raise SystemExit(f"{dst}: {size} bytes is over the 10 MB limit of shipped weights")
    config = json.loads((run / "config.json").read_text())
    record = {
        "model": name,
        "file": dst.name,
        "bytes": size,
        "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
        "step": int(ckpt["step"]),
        "hours": _hours(run, int(ckpt["step"])),
        "recipe": {k: v for k, v in config.items() if k != "data"},
        "data": config.get("data"),
        "init": ckpt.get("init"),
        "validation": ckpt.get("best_metrics"),
        "bench": bench,
        "note": note,
    }
    write_json(WEIGHTS / f"{name}.json", record)
    return dst


def refresh_bench(bench: dict, name: str = "dcp-mn") -> Path:
    """Replace the shipped record's bench figures by a newer run's (the code changed, the weights did not)."""
    path = WEIGHTS / f"{name}.json"
    record = json.loads(path.read_text())
    weights = WEIGHTS / record["file"]
    if hashlib.sha256(weights.read_bytes()).hexdigest() != record["sha256"]:
        raise SystemExit(f"{weights}: not the file {path.name} describes")
    record["bench"] = bench
    write_json(path, record)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, nargs="?", help="run folder with best.pt, config.json, metrics.jsonl")
    ap.add_argument("--bench", type=Path, default=None, help="JSON of the bench figures it reached")
    ap.add_argument("--note", default="", help="one line on how it was trained")
    args = ap.parse_args(argv)
    bench = _bench_rows(json.loads(args.bench.read_text())) if args.bench else None
    if args.run is None:
        if bench is None:
            ap.error("give a run folder, or --bench alone to refresh the shipped record's figures")
        print(f"wrote the bench figures of {args.bench} into {refresh_bench(bench)}")
        return 0
    dst = ship(args.run, bench, args.note)
    print(f"wrote {dst} ({dst.stat().st_size / 1e6:.2f} MB) and {dst.with_suffix('.json').name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
