"""Outputs of a 6D detection evaluation: scores.json under the toolkit's keys, errors.csv (every scored
estimate's errors to every GT instance of its object) and the terminal table."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from rich import box
from rich.table import Table

from posereg.fsutil import atomic_write
from posereg.metrics.bootstrap import Interval
from posereg.metrics.detection import DETECTION_METRICS
from posereg.metrics.detection_eval import DetectionEvaluation

COLUMNS = (  # (key, header) of the printed table
    ("bop24_mAP", "mAP"),
    ("bop24_mAP_mssd", "mAP MSSD"),
    ("bop24_mAP_mspd", "mAP MSPD"),
    ("bop24_mAP_mssd_mm", "mAP MSSD mm"),
)


def detection_dict(
    method: str,
    ev: DetectionEvaluation,
    dataset: str,
    split: str,
    run: Mapping | None = None,
    differences: Mapping[str, Interval] | None = None,
) -> dict:
    """JSON-ready: the toolkit's scores_bop24.json keys, per-object AP per threshold and their mean,
    the thresholds, counts, bootstrap intervals over images (and ``differences``, paired, by name), and
    the detector the export recorded."""
    m = ev.map
    return {
        "task": "detection",
        "method": method,
        "dataset": dataset,
        "split": split,
        "detector": (run or {}).get("detector"),  # the sidecar's: "oracle: ..." when GT masks stood in
        "scores": ev.summary(),
        "thresholds": {d.key: [float(t) for t in d.thresholds] for d in DETECTION_METRICS},
        "per_object": {
            str(o): {
                **{k: [float(a) for a in aps] for k, aps in d.items()},
                "mean": {k: float(np.mean(aps)) for k, aps in d.items()},
            }
            for o, d in m.per_object.items()
        },
        "gt_per_object": {str(o): n for o, n in m.n_gt_per_object.items()},
        "n_images": len(m.images),
        "n_estimates": ev.n_estimates,
        "n_kept": ev.n_kept,
        "n_scored": ev.n_scored,
        "time_per_image": ev.time_per_image,
        "intervals": {
            k: {"value": v.value, "low": v.low, "high": v.high, "level": v.level, "n_images": v.n_images}
            for k, v in {**m.intervals, **(differences or {})}.items()
        },
    }


def detection_table(rows: Sequence[tuple[str, DetectionEvaluation]], title: str) -> Table:
    """One row per method: the mAPs (with bop24_mAP's interval when drawn) and the time per image."""
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, caption="BOP24 6D detection mAP")
    table.add_column("Method", style="bold", no_wrap=True)
    for _, header in COLUMNS:
        table.add_column(header, justify="right")
    table.add_column("95 % interval (mAP)", justify="right")
    table.add_column("s / image", justify="right")
    for method, ev in rows:
        scores, iv = ev.summary(), ev.map.intervals.get("bop24_mAP")
        t = ev.time_per_image
        table.add_row(
            method,
            *[f"{scores[k]:.3f}" for k, _ in COLUMNS],
            f"[{iv.low:.3f}, {iv.high:.3f}]" if iv is not None else "—",
            "—" if t < 0 else f"{t:.3f}",
        )
    return table


def detection_object_table(method: str, ev: DetectionEvaluation) -> Table:
    """Per object: counted GT instances and the mean AP over each metric's thresholds."""
    table = Table(title=f"{method}: AP per object", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("obj", justify="right")
    table.add_column("GT", justify="right")
    for d in DETECTION_METRICS:
        table.add_column(f"AP {d.key.replace('_', ' ').upper().replace(' MM', ' mm')}", justify="right")
    for o, aps in ev.map.per_object.items():
        row = [f"{np.mean(aps[d.key]):.3f}" for d in DETECTION_METRICS]
        table.add_row(str(o), str(ev.map.n_gt_per_object[o]), *row)
    return table


DETECTION_ERRORS_HEADER = (
    "scene_id",
    "im_id",
    "obj_id",
    "est_row",
    "score",
    "gt_id",
    "visib_fract",
    "mssd_mm",
    "mspd_px",
)


def write_detection_errors_csv(path: str | Path, ev: DetectionEvaluation) -> None:
    """One row per (scored estimate, GT instance of its object in its image), estimates by descending score
    within each image and object, as they are matched: est_row is the estimate's results-CSV line (list
    input: its index), gt_id the instance's index in scene_gt.json; MSSD in mm (inf where the model's
    bounding spheres at the two poses do not overlap, as the toolkit skips them), MSPD in px."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(DETECTION_ERRORS_HEADER)
    for g in ev.groups:
        n_est, n_gt = len(g.est_scores), len(g.gt_visib)
        mssd = np.asarray(g.errors["mssd"], np.float64).reshape(n_est, n_gt)  # (E, G)
        mspd = np.asarray(g.errors["mspd"], np.float64).reshape(n_est, n_gt)  # (E, G)
        for e in range(n_est):
            row = int(g.est_rows[e])
            line = ev.est_lines[row] if ev.est_lines is not None else row
            for k in range(n_gt):
                w.writerow(
                    [
                        g.scene_id,
                        g.im_id,
                        g.obj_id,
                        line,
                        f"{g.est_scores[e]:.6g}",
                        int(g.gt_ids[k]),
                        f"{g.gt_visib[k]:.4f}",
                        f"{mssd[e, k]:.6f}",
                        f"{mspd[e, k]:.6f}",
                    ]
                )
    with atomic_write(path) as f:
        f.write(buf.getvalue())
