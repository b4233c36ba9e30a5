"""From a results list to the BOP24 detection scores, walking the split as the toolkit's
``eval_calc_errors.py`` and ``eval_calc_scores.py`` do in detection mode (scores: metrics/detection.py).

Each image keeps its top 100 estimates by score (200 on XYZ-IBD), whatever their object; the target
images' estimates of an object with a GT instance there are scored against every instance of it; an
estimate of an object the image has no GT of, or of an image not targeted, is not scored at all.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop.dataset import BopDataset
from posereg.bop.results import read_results
from posereg.bop.types import Estimate, ImageTarget
from posereg.bop.walk import SceneFiles
from posereg.errors import PoseregError, input_error
from posereg.metrics.bootstrap import DRAWS
from posereg.metrics.compute import GroupPoses, ImageJob, local_store, run_jobs
from posereg.metrics.detection import (
    DetectionGroup,
    DetectionScores,
    detection_map,
    max_estimates_per_image,
)
from posereg.metrics.inputs import data_lines
from posereg.metrics.protocol import VISIB_GT_MIN, vsd_delta

TIME_TOL_S = 0.001  # the toolkit's check_consistent_timings: one image's rows may differ by this much


@dataclass
class DetectionEvaluation:
    """The detection scores of one results list, with what was kept and scored of it."""

    map: DetectionScores
    time_per_image: float  # mean over images of their time (s), -1 when a row has none (as the toolkit)
    n_estimates: int  # rows read
    n_kept: int  # rows within their image's top max_per_image
    n_scored: int  # kept rows in a target image with a GT instance of their object
    groups: list[DetectionGroup] = field(default_factory=list, repr=False)  # their errors, for errors.csv
    est_lines: list[int] | None = None  # results-CSV line of each estimate (None: given as a list)

    def summary(self) -> dict[str, float]:
        """The toolkit's scores_bop24.json keys."""
        return {**self.map.scores, "bop24_average_time_per_image": self.time_per_image}


def keep_top(ests: Sequence[Estimate], limit: int) -> list[int]:
    """Rows kept: each image's first ``limit`` by decreasing score (equal scores: file order), images in
    first-seen order, as the toolkit's load_bop_results leaves them."""
    by_image: dict[tuple[int, int], list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        by_image[(e.scene_id, e.im_id)].append(i)
    return [i for rows in by_image.values() for i in sorted(rows, key=lambda r: -ests[r].score)[:limit]]


def time_per_image(ests: Sequence[Estimate], rows: list[int]) -> float:
    """The mean per-image time of ``rows``; -1 when one has no time (< 0). Rows of one image must agree."""
    times: dict[tuple[int, int], float] = {}
    for r in rows:
        e = ests[r]
        if e.time < 0:
            return -1.0
        t = times.setdefault((e.scene_id, e.im_id), e.time)
        if abs(t - e.time) > TIME_TOL_S:
            raise PoseregError(
                f"scene {e.scene_id} image {e.im_id}: its estimates give different times ({t:g} and "
                f"{e.time:g} s); BOP wants one time per image on every row"
            )
    return float(np.mean(list(times.values())))


def _by_scene(targets: Sequence[ImageTarget]) -> dict[int, list[int]]:
    """Target images by scene, both in first-seen order (the toolkit walks its targets dict so)."""
    out: dict[int, list[int]] = {}
    for t in targets:
        ims = out.setdefault(t.scene_id, [])
        if t.im_id not in ims:
            ims.append(t.im_id)
    return out


def _groups(
    dataset: BopDataset, split: str, targets: Sequence[ImageTarget], ests: Sequence[Estimate], kept: list[int]
) -> tuple[list[DetectionGroup], list[ImageJob]]:
    """One group (and its poses in an image job) per object with GT in a target image."""
    rows_of: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for r in kept:
        rows_of[(ests[r].scene_id, ests[r].im_id, ests[r].obj_id)].append(r)
    store = local_store(dataset)
    files = SceneFiles(dataset, split)
    groups, jobs = [], []
    for sid, ims in _by_scene(targets).items():
        gts, cams, infos = files.gt(sid), files.camera(sid), files.gt_info(sid)
        info_path = dataset.scene_dir(split, sid) / dataset.file_name("scene_gt_info.json")
        if infos is None:
            raise input_error(info_path, "not found: 6D detection needs each GT instance's visib_fract")
        for im in ims:
            if im not in gts or im not in infos or im not in cams:
                raise input_error(info_path, f"target image {im} has no GT, GT info or camera")
            cam, gt, info = cams[im], gts[im], infos[im]
            width = int(cam.width or dataset.preset.image_size[0])
            height = int(cam.height or dataset.preset.image_size[1])
            job = ImageJob(sid, im, cam.K, width, height, None, cam.depth_scale)
            for obj_id in dict.fromkeys(p.obj_id for p in gt):  # objects in GT order, once each
                gt_ids = [j for j, p in enumerate(gt) if p.obj_id == obj_id]
                rows = sorted(rows_of.get((sid, im, obj_id), []), key=lambda r: -ests[r].score)
                groups.append(
                    DetectionGroup(
                        sid,
                        im,
                        obj_id,
                        np.array([info[j].visib_fract for j in gt_ids], np.float64),
                        np.array([ests[r].score for r in rows], np.float64),
                        {},
                        store.get(obj_id).diameter,  # models_eval's, as the toolkit normalises by
                        width,
                        np.array(rows, np.int64),
                        np.array(gt_ids, np.int64),
                    )
                )
                job.groups.append(
                    GroupPoses(
                        obj_id,
                        np.array([gt[j].R for j in gt_ids]).reshape(-1, 3, 3),  # (G, 3, 3)
                        np.array([gt[j].t for j in gt_ids]).reshape(-1, 3),  # (G, 3)
                        np.array([ests[r].R for r in rows], np.float64).reshape(-1, 3, 3),  # (E, 3, 3)
                        np.array([ests[r].t for r in rows], np.float64).reshape(-1, 3),  # (E, 3)
                    )
                )
            jobs.append(job)
    return groups, jobs


def detection_scores(
    results: str | Path | Sequence[Estimate],
    dataset: BopDataset,
    split: str | None = None,
    targets: str | Path | Sequence[ImageTarget] | None = None,
    max_per_image: int | None = None,
    visib_gt_min: float = VISIB_GT_MIN,
    draws: int = DRAWS,
    seed: int = 0,
    workers: int = 0,
) -> DetectionEvaluation:
    """The BOP24 scores of ``results`` (a BOP CSV or its rows) on ``dataset``'s ``split`` (default: the
    preset's test split) for ``targets`` (default: :meth:`BopDataset.image_targets`)."""
    split = split or dataset.preset.test_split
    source = Path(results) if isinstance(results, (str, Path)) else None
    ests = read_results(source, allow_nonfinite_pose=True) if source is not None else list(results)
    if targets is None or isinstance(targets, (str, Path)):
        targets = dataset.image_targets(split, targets)
    limit = max_per_image or max_estimates_per_image(dataset.name)
    kept = keep_top(ests, limit)
    seconds = time_per_image(ests, kept)
    groups, jobs = _groups(dataset, split, targets, ests, kept)
    errors = run_jobs(jobs, dataset, ("mssd", "mspd"), vsd_delta(dataset.name), workers)
    for g, e in zip(groups, (e for job_errors in errors for e in job_errors), strict=True):
        g.errors = e
    scores = detection_map(groups, visib_gt_min, draws=draws, seed=seed)
    n_scored = sum(len(g.est_scores) for g in groups)
    lines = data_lines(source) if source is not None else None
    return DetectionEvaluation(scores, seconds, len(ests), len(kept), n_scored, groups, lines)
