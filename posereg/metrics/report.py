"""Outputs of an evaluation: scores.json, per-target errors.csv and the terminal table (paper Tables 1–3)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from rich import box
from rich.table import Table

from posereg.fsutil import atomic_write, write_json
from posereg.metrics.bootstrap import Interval
from posereg.metrics.evaluate import Scores
from posereg.metrics.protocol import COLUMNS, SPECS, VSD_TAUS

HEADERS = {
    "rot_5": "R5°",
    "rot_10": "R10°",
    "rot_20": "R20°",
    "trans_1cm": "t1cm",
    "trans_2cm": "t2cm",
    "trans_5cm": "t5cm",
    "add_0.1d": "ADD",
    "vsd": "VSD",
    "mssd": "MSSD",
    "mspd": "MSPD",
    "ar": "AR",
}
ERROR_UNITS = {"rot": "deg", "trans": "mm", "add": "mm", "mssd": "mm", "mspd": "px"}


def _fmt(v: float | None, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def scores_dict(s: Scores, intervals: Mapping[str, Interval] | None = None) -> dict:
    """JSON-ready summary: overall and per-object values, recall per threshold, what was skipped and why,
    and the bootstrap intervals given (metrics/bootstrap.py), by name."""

    def num(v):
        return None if v is None or not math.isfinite(v) else float(v)

    rec = {}
    for m, r in s.recalls.items():
        entry = {"thresholds": [float(x) for x in r.thresholds], "average_recall": r.average}
        if m == "vsd":
            entry["taus"] = [float(x) for x in VSD_TAUS]
            entry["recall"] = [[float(x) for x in row] for row in r.overall]  # [τ][θ]
        else:
            entry["recall"] = [float(x) for x in r.overall]
        rec[m] = entry
    return {
        "method": s.method,
        "dataset": s.dataset,
        "split": s.split,
        "metrics": list(s.metrics),
        "scores": {k: num(v) for k, v in s.overall.items()},
        "per_object": {str(o): {k: num(v) for k, v in d.items()} for o, d in s.per_object.items()},
        "targets_per_object": {
            str(o): n for o, n in next(iter(s.recalls.values())).n_targets_per_object.items()
        }
        if s.recalls
        else {},
        "recalls": rec,
        "n_targets": s.n_targets,
        "n_estimates": s.n_estimates,
        "n_evaluated": s.n_evaluated,
        "skipped": s.skipped,
        "warnings": s.warnings,
        "time_per_image": s.time_per_image,
        "seconds": s.seconds,
        "instances_per_second": s.instances_per_second,
        "intervals": {
            k: {"value": v.value, "low": v.low, "high": v.high, "level": v.level, "n_images": v.n_images}
            for k, v in (intervals or {}).items()
        },
    }


def write_scores_json(path: str | Path, s: Scores, intervals: Mapping[str, Interval] | None = None) -> None:
    write_json(path, scores_dict(s, intervals))


def errors_csv_header(s: Scores) -> list[str]:
    cols = ["scene_id", "im_id", "obj_id", "gt_id", "visib_fract", "valid", "est_row", "score"]
    for m in s.metrics:
        if m == "vsd":
            cols += [f"vsd_tau{t:.2f}" for t in VSD_TAUS]
        else:
            cols.append(f"{m}_{ERROR_UNITS[m]}")
    return cols


def write_errors_csv(path: str | Path, s: Scores) -> None:
    """One row per GT instance of every target; est_row: the estimate's results-CSV line (list input: its
    index), −1 = no estimate."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(errors_csv_header(s))
    for r in s.records:
        row = [
            r.scene_id,
            r.im_id,
            r.obj_id,
            r.gt_id,
            f"{r.visib_fract:.4f}",
            int(r.valid),
            -1 if r.est_row < 0 else (s.est_lines[r.est_row] if s.est_lines is not None else r.est_row),
            "" if math.isnan(r.score) else f"{r.score:.6g}",
        ]
        for m in s.metrics:
            v = r.errors.get(m)
            if m == "vsd":
                row += [f"{x:.6f}" for x in v] if v is not None else [""] * len(VSD_TAUS)
            else:
                row.append("" if v is None else f"{v:.6f}")
        w.writerow(row)
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def summary_table(all_scores: Sequence[Scores], title: str | None = None) -> Table:
    """One row per method, columns as the paper's Tables 1–3 (— where a metric was not computed)."""
    first = all_scores[0]
    table = Table(
        title=title or f"{first.dataset} / {first.split} — {first.n_targets} targets",
        caption="rotation / translation / ADD(-S) 0.1d: recall; VSD, MSSD, MSPD: BOP19 average recall",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    table.add_column("Method", style="bold", no_wrap=True)
    keys = [k for k, _, _ in COLUMNS] + ["ar"]
    for k in keys:
        table.add_column(HEADERS[k], justify="right")
    for s in all_scores:
        table.add_row(
            s.method,
            *[_fmt(s.overall.get(k), 2 if k.startswith(("rot", "trans", "add")) else 3) for k in keys],
        )
    return table


def object_table(s: Scores) -> Table:
    """Per-object values of one method."""
    table = Table(title=f"{s.method}: per object", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("obj", justify="right")
    table.add_column("n", justify="right")
    keys = [k for k, _, _ in COLUMNS] + ["ar"]
    for k in keys:
        table.add_column(HEADERS[k], justify="right")
    counts = next(iter(s.recalls.values())).n_targets_per_object if s.recalls else {}
    for o, d in s.per_object.items():
        table.add_row(
            str(o),
            str(counts.get(o, 0)),
            *[_fmt(d.get(k), 2 if k.startswith(("rot", "trans", "add")) else 3) for k in keys],
        )
    return table


def metric_label(metric: str) -> str:
    return SPECS[metric].label
