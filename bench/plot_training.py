"""The training curve of a run: held-out rendered pairs and the real check set against steps and hours.

    python bench/plot_training.py RUN_DIR --out docs/training-long.png

Reads RUN_DIR/metrics.jsonl (validation rows: ``val_*``, and ``check_*`` when the run had ``--check``),
writes a PNG and prints a markdown table of every validation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rows(run: Path) -> tuple[list[dict], list[dict]]:
    """(validation rows, training log rows) of a run's metrics.jsonl."""
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [r for r in lines if "val_rot_median" in r], [r for r in lines if "samples_per_s" in r]


def hours_at(step: int, log: list[dict], batch: int) -> float:
    """Training hours to ``step``: each logged interval's steps at the throughput logged at its end (a resumed
    run restarts its throughput average, so the intervals add up across segments)."""
    hours, prev = 0.0, 0
    for r in sorted(log, key=lambda r: r["step"]):
        upto = min(r["step"], step)
        if upto > prev:
            hours += (upto - prev) * batch / max(r["samples_per_s"], 1e-9) / 3600.0
            prev = upto
        if r["step"] >= step:
            break
    return hours


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    val, log = rows(args.run)
    batch = json.loads((args.run / "config.json").read_text())["batch_size"]
    steps = [r["step"] for r in val]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    a.plot(steps, [r["val_rot_median"] for r in val], "o-", label="held-out rendered pairs")
    b.plot(steps, [r["val_acc10"] for r in val], "o-", label="held-out rendered pairs")
    if "check_rot_median" in val[0]:
        a.plot(steps, [r["check_rot_median"] for r in val], "s-", label="real YCB-V check set")
        b.plot(steps, [r["check_acc10"] for r in val], "s-", label="real YCB-V check set")
    a.set(xlabel="step", ylabel="median rotation error (°), network alone", title="rotation error")
    b.set(xlabel="step", ylabel="share < 10°", title="accuracy at 10°")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        top = ax.secondary_xaxis("top", functions=(lambda s: s, lambda s: s))
        top.set_xticks(ax.get_xticks()[1:-1])
        top.set_xticklabels(
            [f"{hours_at(int(s), log, batch):.1f} h" for s in ax.get_xticks()[1:-1]], fontsize=7
        )
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    check = "check_rot_median" in val[0]
    head = "| step | hours | held-out median ° | held-out < 10° |" + (
        " real check median ° | real check < 10° |" if check else ""
    )
    print(head)
    print("|" + "---:|" * (6 if check else 4))
    for r in val:
        cells = [
            str(r["step"]),
            f"{hours_at(r['step'], log, batch):.2f}",
            f"{r['val_rot_median']:.1f}",
            f"{r['val_acc10']:.3f}",
        ]
        if check:
            cells += [f"{r['check_rot_median']:.1f}", f"{r['check_acc10']:.3f}"]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
