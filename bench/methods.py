"""One method over one test set: export with ``posereg.export``, evaluate, one table row."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.inputs import TestSet
from bench.modes import INLIER_MM, NO_NETWORK_ROW, log
from posereg.bop import Estimate, read_results
from posereg.fsutil import write_json
from posereg.metrics import Scores


def fmt(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


@dataclass
class Row:
    """One method on one test set."""

    method: str
    overall: dict
    n_targets: int
    ms_per_instance: float | None
    pred_matches: float | None = None
    true_inliers: float | None = None
    failures: int = 0
    scores: Scores | None = field(default=None, repr=False, compare=False)  # for the paired intervals
    error: str | None = None  # the method could not be built or run: the row says so, it is not dropped
    csv: Path | None = None  # its results file and targets file, to score it again (rescore)
    targets: Path | None = None


def rescore(row: Row, ts: TestSet, models_info: Path) -> Row:
    """``row``'s results scored again with another models_info.json (symmetry annotations). VSD does not
    depend on them (it compares depth renders), so the row's own is kept and only the rest is recomputed."""
    from posereg.bop import BopDataset
    from posereg.metrics import evaluate

    if row.error is not None or row.csv is None or not row.csv.is_file() or row.overall.get("vsd") is None:
        return row
    ds = BopDataset(ts.dataset.root, ts.dataset.name, models_info)
    metrics = ("rot", "trans", "add", "mssd", "mspd")
    scores = evaluate(read_results(row.csv), ds, ts.split, targets=row.targets, metrics=metrics)
    overall = {**scores.overall, "vsd": row.overall["vsd"]}
    overall["ar"] = (overall["vsd"] + overall["mssd"] + overall["mspd"]) / 3.0
    return Row(row.method, overall, scores.n_targets, row.ms_per_instance, failures=row.failures)


def _targets_file(ts: TestSet, images: set[tuple[int, int]] | None, path: Path) -> Path | None:
    if images is None:
        return None
    targets = ts.dataset.all_targets(ts.split) if ts.all_instances else ts.dataset.targets(ts.split)
    chosen = [t for t in targets if (t.scene_id, t.im_id) in images]
    write_json(path, [t.__dict__ for t in chosen])
    return path


def run_method(name: str, ts: TestSet, ckpts: dict[str, Path], work: Path, seed: int) -> Row:
    """Export ``name`` on ``ts`` (restricted to ``ts.images``) and evaluate it; a method that cannot be
    built gives a row marked failed (``error``)."""
    from posereg.export import export_dataset
    from posereg.methods.registry import make_method
    from posereg.metrics import evaluate

    base = name.removesuffix("+icp")
    tag = ts.name.split()[0].lower()
    out_dir = work / "results" / tag
    out_dir.mkdir(parents=True, exist_ok=True)
    csv = out_dir / f"{name.replace('+', '-')}_{ts.dataset.name}-{ts.split}.csv"
    targets = _targets_file(ts, ts.images, out_dir / f"targets-{tag}.json")
    try:
        if base in ckpts:
            icp = "point" if name.endswith("+icp") else None
            method = make_method(str(ckpts[base]), icp=icp, hypotheses=24, seed=seed)
        elif name == NO_NETWORK_ROW:
            method = make_method("icp+icp", hypotheses=24, seed=seed)
        else:
            method = make_method(name, seed=seed)
    except Exception as e:  # e.g. PPF without opencv-contrib; a bug too: reported as a failed row
        log(f"  {name}: FAILED ({type(e).__name__}: {e})")
        return Row(name, {}, 0, None, error=f"{type(e).__name__}: {e}")
    matches: list[tuple[int, int]] = []

    def on_result(inst, result) -> None:
        if result.match_points is None:
            return
        gt = ts.dataset.scene_gt(ts.split, inst.scene_id)[inst.im_id][inst.gt_index]
        src, tgt = result.match_points[:, 0], result.match_points[:, 1]
        d = np.linalg.norm(src @ gt.R.T + gt.t - tgt, axis=1)
        matches.append((len(d), int((d < INLIER_MM).sum())))

    if csv.exists():
        csv.unlink()  # a benchmark row is always measured in this run
    report = export_dataset(
        ts.dataset,
        ts.split,
        method,
        csv,
        all_instances=ts.all_instances and targets is None,  # chosen images come as a targets file
        targets=targets,
        seed=seed,
        on_result=on_result,
    )
    ests: list[Estimate] = read_results(csv) if csv.is_file() else []
    scores = evaluate(ests, ts.dataset, ts.split, targets=targets, method=name)
    ms = report.median_ms().get("total")
    row = Row(
        name,
        scores.overall,
        scores.n_targets,
        ms,
        failures=len(report.failures),
        scores=scores,
        csv=csv,
        targets=targets,
    )
    if matches:
        row.pred_matches = statistics.mean(m for m, _ in matches)
        row.true_inliers = statistics.mean(i for _, i in matches)
    log(f"  {name:16s} AR {fmt(scores.overall.get('ar'))}  ms {fmt(ms, 0)}  failures {row.failures}")
    return row
