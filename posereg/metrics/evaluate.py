"""``evaluate``: score BOP results against a dataset's GT with the BOP19 protocol plus the paper's extras.

Data flow: estimates (CSV or list) → validation → targets grouped per (scene, image, object) with the
top ``inst_count`` estimates by score → errors per image (:mod:`posereg.metrics.compute`, parallel) →
recall per threshold (:mod:`posereg.metrics.recall`) → :class:`Scores`.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.results import read_results
from posereg.bop.types import Estimate, Target
from posereg.errors import PoseregError, input_error
from posereg.metrics.compute import GroupPoses, ImageJob, run_jobs
from posereg.metrics.matching import assign
from posereg.metrics.protocol import (
    ALL_METRICS,
    BOP_METRICS,
    COLUMNS,
    SPECS,
    VISIB_GT_MIN,
    VSD_TAUS,
    vsd_delta,
)
from posereg.metrics.recall import ImageCounts, Recalls, TargetGroup, image_counts, recalls

ORTHONORMAL_TOL = 1e-2  # |R Rᵀ − I| above this is reported (BOP accepts such R; real GT reaches 2e-3)


@dataclass
class TargetRecord:
    """One GT instance of a target object, with the estimate assigned to it (est_row −1: none)."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    visib_fract: float
    valid: bool
    est_row: int  # index in the estimate list (its CSV line: Scores.est_lines[est_row]), −1 = no estimate
    score: float
    errors: dict[str, float | list[float]]  # rot deg, trans/add/mssd mm, mspd px, vsd per τ


@dataclass
class Scores:
    """Result of :func:`evaluate`: summary values, per-object values, recall curves and per-target records."""

    method: str
    dataset: str
    split: str
    metrics: tuple[str, ...]  # metrics actually computed
    overall: dict[str, float | None]  # COLUMNS keys + "ar" (None when a BOP metric was skipped)
    per_object: dict[int, dict[str, float | None]]
    recalls: dict[str, Recalls]  # at the protocol thresholds
    curves: dict[str, Recalls]  # at the dense plot thresholds
    n_targets: int  # valid GT instances (the recall denominator)
    n_estimates: int  # estimates read
    n_evaluated: int  # estimates scored (top inst_count of a target)
    records: list[TargetRecord] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # metric → why it was not computed
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    est_lines: list[int] | None = None  # results-CSV line of each estimate (None: estimates given as a list)
    time_per_image: float | None = None  # mean of the per-image times (None if any is −1), as BOP reports
    image_counts: dict[str, ImageCounts] = field(default_factory=dict)  # per metric, for metrics/bootstrap.py

    @property
    def instances_per_second(self) -> float:
        return self.n_targets / self.seconds if self.seconds > 0 else 0.0


def data_lines(path: Path) -> list[int]:
    """File line number of each data row of a results CSV (blank lines skipped, header on the first line)."""
    text = path.read_text(encoding="utf-8").lstrip("\ufeff")
    return [i for i, ln in enumerate(text.splitlines(), start=1) if ln.strip()][1:]


def _label(lines: list[int] | None, i: int) -> str:
    return f"row {lines[i]}" if lines is not None else f"estimate {i}"


def _check_estimates(
    ests: list[Estimate],
    dataset: BopDataset,
    split: str,
    source: Path | None,
    lines: list[int] | None,
    scene_gt: Callable[[int], dict],
) -> tuple[list[str], set[int]]:
    """Refuse ids the dataset lacks and duplicate rows → (warnings, indices of non-finite poses).

    An estimate whose R or t holds NaN or inf is kept as a wrong estimate of its target (the BOP toolkit's
    errors are then NaN, which pass no threshold); one warning names them."""
    where = source if source is not None else dataset.root
    scenes = set(dataset.scene_ids(split))
    objs = set(dataset.models_info)
    seen: dict[tuple, int] = {}
    warnings = []
    nonfinite: set[int] = set()
    for i, e in enumerate(ests):
        lab = _label(lines, i)
        if not np.isfinite(e.score):
            raise input_error(where, f"{lab}: score holds NaN or inf")
        if not (np.all(np.isfinite(e.R)) and np.all(np.isfinite(e.t))):
            nonfinite.add(i)
        if e.obj_id not in objs:
            raise input_error(where, f"{lab}: obj_id {e.obj_id} is not in {dataset.name}'s models_info")
        if e.scene_id not in scenes:
            raise input_error(
                where, f"{lab}: scene_id {e.scene_id} is not in split '{split}' of {dataset.root}"
            )
        if e.im_id not in scene_gt(e.scene_id):
            raise input_error(
                where, f"{lab}: im_id {e.im_id} is not in scene {e.scene_id} of split '{split}'"
            )
        key = (
            e.scene_id,
            e.im_id,
            e.obj_id,
            np.asarray(e.R, np.float64).tobytes(),
            np.asarray(e.t).tobytes(),
        )
        if key in seen:
            raise input_error(where, f"{lab}: duplicate of {_label(lines, seen[key])} (same ids and pose)")
        seen[key] = i
        if i in nonfinite:
            continue
        dev = float(np.abs(np.asarray(e.R) @ np.asarray(e.R).T - np.eye(3)).max())
        if dev > ORTHONORMAL_TOL or np.linalg.det(e.R) <= 0:
            warnings.append(
                f"{where}: {lab}: R is not a rotation (|RRᵀ−I| = {dev:.3g}, det = "
                f"{np.linalg.det(e.R):.3g}); scored as given, as the BOP toolkit does"
            )
    if nonfinite:
        first = sorted(nonfinite)
        shown = ", ".join(_label(lines, i) for i in first[:5]) + (", …" if len(first) > 5 else "")
        warnings.append(
            f"{where}: {len(first)} estimate(s) with a non-finite R or t ({shown}) count as wrong estimates "
            "of their targets"
        )
    return warnings, nonfinite


def _method_name(source: Path | None) -> str:
    return source.stem.split("_")[0] if source is not None else "estimates"


def evaluate(
    results: Sequence[Estimate] | str | Path,
    dataset: BopDataset,
    split: str | None = None,
    targets: Sequence[Target] | str | Path | None = None,
    metrics: Sequence[str] = ALL_METRICS,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
    method: str | None = None,
) -> Scores:
    """Score ``results`` (a BOP CSV path or estimates) on ``split`` of ``dataset``.

    targets: a targets JSON path or list (default: ROOT/test_targets_bop19.json for the test split, else every
    GT instance). metrics ⊆ ``ALL_METRICS``. VSD needs the split's depth images; without them it is skipped
    (``Scores.skipped`` says why) and AR is None. ``progress(done, total)`` is called per image.
    """
    t0 = time.perf_counter()
    split = split or dataset.preset.test_split
    metrics = tuple(dict.fromkeys(metrics))
    bad = [m for m in metrics if m not in ALL_METRICS]
    if bad or not metrics:
        raise PoseregError(
            f"unknown metric(s) {','.join(bad) or '(none)'}; choose from {','.join(ALL_METRICS)}"
        )
    source = Path(results) if isinstance(results, (str, Path)) else None
    ests = read_results(source, allow_nonfinite_pose=True) if source is not None else list(results)
    if source is not None and not ests:
        raise input_error(source, "no estimates (header only)")

    gt_cache: dict[int, dict] = {}

    def scene_gt(sid: int) -> dict:
        if sid not in gt_cache:
            gt_cache[sid] = dataset.scene_gt(split, sid)
        return gt_cache[sid]

    lines = data_lines(source) if source is not None else None
    warnings, nonfinite = _check_estimates(ests, dataset, split, source, lines, scene_gt)
    if isinstance(targets, (str, Path)):
        tlist = dataset.targets(split, targets)
    elif targets is None:
        tlist = dataset.targets(split)
    else:
        tlist = list(targets)
    tsrc = targets if isinstance(targets, (str, Path)) else dataset.root
    if not tlist:
        raise input_error(tsrc, "no targets to evaluate")
    unknown = sorted({t.obj_id for t in tlist} - set(dataset.models_info))
    if unknown:
        raise input_error(tsrc, f"targets name obj_id {unknown[0]}, which is not in models_info")

    # the toolkit normalises by the diameters of models_eval/models_info.json
    eval_info = dataset.models_info_path or dataset.models_dir(eval=True) / "models_info.json"
    diameters = (
        {o: v["diameter"] for o, v in io.read_models_info(eval_info).items()} if eval_info.is_file() else {}
    )

    skipped: dict[str, str] = {}
    if "vsd" in metrics:
        why = _missing_depth(dataset, split, tlist)
        if why:
            skipped["vsd"] = why
    computed = tuple(m for m in metrics if m != "vsd" or "vsd" not in skipped)
    jobs, groups, job_groups, no_info = _build_jobs(
        dataset, split, tlist, ests, scene_gt, diameters, want_depth="vsd" in computed, nonfinite=nonfinite
    )
    if no_info:
        warnings.append(
            f"scene(s) {sorted(no_info)} have no scene_gt_info.json: every GT instance counts as a "
            f"target (no visib_fract ≥ {VISIB_GT_MIN} filter)"
        )

    errs = run_jobs(jobs, dataset, computed, vsd_delta(dataset.name), workers, progress)
    for idx, job_errs in zip(job_groups, errs, strict=True):
        for k, e in zip(idx, job_errs, strict=True):
            groups[k].errors = e
            wrong = [i for i, r in enumerate(groups[k].est_rows) if int(r) in nonfinite]
            for m in e:  # a non-finite pose is wrong by every metric at every threshold
                e[m][wrong] = np.inf

    s = _scores(
        groups,
        ests,
        computed,
        skipped,
        warnings,
        dataset,
        split,
        method or _method_name(source),
        time.perf_counter() - t0,
    )
    s.est_lines = lines
    s.time_per_image, time_warning = _time_per_image(ests, lines)
    if time_warning:
        s.warnings.append(f"{source if source is not None else 'estimates'}: {time_warning}")
    return s


def _time_per_image(ests: list[Estimate], lines: list[int] | None) -> tuple[float | None, str | None]:
    """BOP's average time per image, and a warning when one image's estimates disagree on it."""
    times: dict[tuple[int, int], float] = {}
    for i, e in enumerate(ests):
        if e.time < 0:
            return None, None
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > 1e-3:
            return None, (
                f"{_label(lines, i)}: time {e.time} differs from {times[key]} for the same image "
                "(BOP requires one time per image); no time per image reported"
            )
        times.setdefault(key, e.time)
    return (float(np.mean(list(times.values()))) if times else None), None


def _missing_depth(dataset: BopDataset, split: str, tlist: list[Target]) -> str | None:
    """Why VSD cannot run (a target image without depth), or None."""
    images = sorted({(t.scene_id, t.im_id) for t in tlist})
    missing = [k for k in images if not dataset.image_path(split, *k, "depth").is_file()]
    if not missing:
        return None
    return (
        f"VSD skipped: {len(missing)} of {len(images)} target images have no depth image "
        f"(e.g. {dataset.image_path(split, *missing[0], 'depth')})"
    )


def _build_jobs(
    dataset: BopDataset,
    split: str,
    tlist: list[Target],
    ests: list[Estimate],
    scene_gt: Callable[[int], dict],
    diameters: dict[int, float],
    want_depth: bool,
    nonfinite: set[int] | frozenset[int] = frozenset(),
) -> tuple[list[ImageJob], list[TargetGroup], list[list[int]], set[int]]:
    """One job per target image, one group per target (its top ``inst_count`` estimates by score).

    nonfinite: estimates whose errors are set to inf afterwards; they are computed at a pose 1 km away."""

    def pose(r: int) -> tuple[np.ndarray, np.ndarray]:
        if r in nonfinite:
            return np.eye(3), np.array([0.0, 0.0, 1e6])
        return np.asarray(ests[r].R, np.float64), np.asarray(ests[r].t, np.float64)

    by_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(i)
    tgt_by_image: dict[tuple[int, int], dict[int, Target]] = defaultdict(dict)
    for t in tlist:  # a target listed twice counts once, as in the toolkit
        tgt_by_image[(t.scene_id, t.im_id)][t.obj_id] = t
    jobs: list[ImageJob] = []
    groups: list[TargetGroup] = []
    job_groups: list[list[int]] = []
    info_cache: dict[int, dict | None] = {}
    cam_cache: dict[int, dict] = {}
    no_info: set[int] = set()
    for (sid, im_id), tg in sorted(tgt_by_image.items()):
        if sid not in cam_cache:
            cam_cache[sid] = dataset.scene_camera(split, sid)
            info_cache[sid] = dataset.scene_gt_info(split, sid)
        gts = scene_gt(sid).get(im_id)
        cam = cam_cache[sid].get(im_id)
        if gts is None or cam is None:
            raise input_error(dataset.scene_dir(split, sid), f"target image {im_id} has no GT or camera")
        infos = (info_cache[sid] or {}).get(im_id)
        if infos is None:
            no_info.add(sid)
        width = int(cam.width or dataset.preset.image_size[0])
        height = int(cam.height or dataset.preset.image_size[1])
        depth_path = dataset.image_path(split, sid, im_id, "depth") if want_depth else None
        job = ImageJob(sid, im_id, cam.K, width, height, depth_path, cam.depth_scale)
        idx = []
        for obj_id, t in sorted(tg.items()):
            gt_ids = np.array([j for j, p in enumerate(gts) if p.obj_id == obj_id], np.int64)
            visib = np.array([infos[j].visib_fract if infos else np.nan for j in gt_ids], np.float64)
            valid = (visib >= VISIB_GT_MIN) if infos else np.ones(len(gt_ids), bool)
            rows = by_key.get((sid, im_id, obj_id), [])
            rows = sorted(rows, key=lambda r: ests[r].score, reverse=True)[: max(t.inst_count, 0)]
            diameter = float(diameters.get(obj_id, dataset.models_info[obj_id]["diameter"]))
            scores = np.array([ests[r].score for r in rows], np.float64)
            idx.append(len(groups))
            groups.append(
                TargetGroup(
                    sid,
                    im_id,
                    obj_id,
                    gt_ids,
                    valid,
                    visib,
                    np.array(rows, np.int64),
                    scores,
                    diameter,
                    width,
                )
            )
            job.groups.append(
                GroupPoses(
                    obj_id,
                    np.array([gts[j].R for j in gt_ids]).reshape(-1, 3, 3),  # (G, 3, 3)
                    np.array([gts[j].t for j in gt_ids]).reshape(-1, 3),  # (G, 3)
                    np.array([pose(r)[0] for r in rows], np.float64).reshape(-1, 3, 3),  # (E, 3, 3)
                    np.array([pose(r)[1] for r in rows], np.float64).reshape(-1, 3),  # (E, 3)
                )
            )
        jobs.append(job)
        job_groups.append(idx)
    return jobs, groups, job_groups, no_info


def _scores(
    groups: list[TargetGroup],
    ests: list[Estimate],
    computed: tuple[str, ...],
    skipped: dict[str, str],
    warnings: list[str],
    dataset: BopDataset,
    split: str,
    method: str,
    seconds: float,
) -> Scores:
    n_taus = len(VSD_TAUS)
    rec = {m: recalls(groups, m, n_taus=n_taus) for m in computed}
    curves = {m: recalls(groups, m, SPECS[m].curve, n_taus=n_taus) for m in computed}
    obj_ids = sorted({g.obj_id for g in groups})

    def summary(pick: Callable[[Recalls], np.ndarray]) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for key, metric, th in COLUMNS:
            if metric not in rec:
                out[key] = None
                continue
            r = pick(rec[metric])
            if th is None:
                out[key] = float(np.mean(r))
            else:
                out[key] = float(r[..., list(SPECS[metric].thresholds).index(th)])
        bop = [out[m] for m in BOP_METRICS]
        out["ar"] = float(np.mean(bop)) if all(v is not None for v in bop) else None
        return out

    overall = summary(lambda r: r.overall)
    per_object = {o: summary(lambda r, o=o: r.per_object[o]) for o in obj_ids}
    if overall["ar"] is None:
        miss = [m for m in BOP_METRICS if m not in rec]
        skipped["ar"] = f"AR not reported: it needs VSD, MSSD and MSPD ({', '.join(miss)} not computed)"
    for m in ALL_METRICS:
        if m not in computed and m not in skipped:
            skipped[m] = f"{m} not requested"
    n_targets = sum(g.n_valid for g in groups)
    return Scores(
        method=method,
        dataset=dataset.name,
        split=split,
        metrics=computed,
        overall=overall,
        per_object=per_object,
        recalls=rec,
        curves=curves,
        n_targets=n_targets,
        n_estimates=len(ests),
        n_evaluated=sum(len(g.est_rows) for g in groups),
        records=_records(groups, computed),
        image_counts={m: image_counts(groups, m, n_taus) for m in computed if m in BOP_METRICS},
        skipped=skipped,
        warnings=warnings,
        seconds=seconds,
    )


def _records(groups: list[TargetGroup], computed: tuple[str, ...]) -> list[TargetRecord]:
    """One record per GT instance of each target; estimates assigned greedily by score, smallest error."""
    key = next((m for m in ("mssd", "add", "trans", "mspd", "rot", "vsd") if m in computed), None)
    out = []
    for g in groups:
        E, G = len(g.est_rows), len(g.gt_ids)
        owner = np.full(G, -1, np.int64)
        if E and key is not None:
            e = g.errors[key] if key != "vsd" else g.errors[key].mean(-1)
            for i, j in enumerate(assign(e.reshape(E, G), g.gt_valid)):
                if j >= 0:
                    owner[j] = i
        for j in range(G):
            i = int(owner[j])
            errs: dict[str, float | list[float]] = {}
            if i >= 0:
                for m in computed:
                    v = g.errors[m][i, j]
                    errs[m] = [float(x) for x in v] if m == "vsd" else float(v)
            out.append(
                TargetRecord(
                    g.scene_id,
                    g.im_id,
                    g.obj_id,
                    int(g.gt_ids[j]),
                    float(g.gt_visib[j]),
                    bool(g.gt_valid[j]),
                    int(g.est_rows[i]) if i >= 0 else -1,
                    float(g.est_scores[i]) if i >= 0 else float("nan"),
                    errs,
                )
            )
    return out
