"""6D detection scores as the BOP toolkit's ``eval_bop24_pose.py`` computes them: mAP over MSSD and MSPD.

Per (image, object), estimates take GT instances greedily by score (:func:`~posereg.metrics.matching.
greedy_match`, every GT instance of the object eligible, also the barely visible ones). An estimate matched
to a GT instance visible below ``visib_gt_min`` (0.1) is dropped, neither true nor false positive; that GT
is not counted. Estimates are ranked over the split per object; AP is the 101-point interpolated area
(``score.calc_ap``); mAP = mean over objects with a counted GT of the mean AP over thresholds. As in the
toolkit, an estimate of an object with no GT instance in its image is not scored at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from posereg.errors import PoseregError
from posereg.metrics.bootstrap import DRAWS, LEVEL, Interval, _interval, image_weights
from posereg.metrics.matching import greedy_match, score_order
from posereg.metrics.protocol import MSPD_THETAS, MSSD_THETAS, REFERENCE_WIDTH_PX, VISIB_GT_MIN

# range(2, 21, 2) as eval_bop24_pose.py writes it: MSSD thresholds in mm, not normalised (since 2025)
MSSD_MM_THETAS = np.arange(2, 21, 2).astype(np.float64)  # (10,) mm
RECALL_POINTS = np.linspace(0.0, 1.0, 101)  # (101,) where precision is read (COCO's recall thresholds)
MAX_ESTIMATES_PER_IMAGE = 100  # the toolkit keeps the top 100 estimates of an image by score ...
MAX_ESTIMATES_PER_IMAGE_BY_DATASET = {"xyzibd": 200}  # ... 200 on XYZ-IBD


def max_estimates_per_image(dataset: str) -> int:
    """How many estimates of an image the toolkit keeps (by score) on ``dataset``: 100, 200 on XYZ-IBD."""
    return MAX_ESTIMATES_PER_IMAGE_BY_DATASET.get(dataset, MAX_ESTIMATES_PER_IMAGE)


TP, FP, IGNORED = 1, 0, -1  # what an estimate is at one threshold
_CHUNK = 2_000_000  # max draws × estimates held at once by the bootstrap


@dataclass(frozen=True)
class DetectionMetric:
    """One mAP of the BOP24 scores: which error, how it is normalised, its thresholds (error < θ)."""

    key: str  # "mssd", "mssd_mm", "mspd": the toolkit's error-type name in bop24_mAP_<key>
    error: str  # "mssd" (mm) or "mspd" (px) in DetectionGroup.errors
    normalise: str  # "diameter" | "none" | "width"
    thresholds: tuple[float, ...]


DETECTION_METRICS: tuple[DetectionMetric, ...] = (
    DetectionMetric("mssd", "mssd", "diameter", tuple(MSSD_THETAS)),
    DetectionMetric("mssd_mm", "mssd", "none", tuple(MSSD_MM_THETAS)),
    DetectionMetric("mspd", "mspd", "width", tuple(MSPD_THETAS)),
)


@dataclass
class DetectionGroup:
    """One (scene, image, object) with at least one GT instance: the GT visibilities, the image's
    estimates of that object in input order (ties in score keep it) and their errors to every instance."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_visib: np.ndarray  # (G,) visib_fract of each GT instance of the object in the image
    est_scores: np.ndarray  # (E,)
    errors: dict[str, np.ndarray]  # "mssd" (E, G) mm, "mspd" (E, G) px
    diameter: float  # mm (models_eval)
    width: int  # image width, px (MSPD normalisation)
    est_rows: np.ndarray | None = None  # (E,) indices into the caller's estimate list
    gt_ids: np.ndarray | None = None  # (G,) each instance's index in the image's scene_gt list


def normalised_errors(g: DetectionGroup, metric: DetectionMetric) -> np.ndarray:
    """The group's errors in ``metric``'s threshold units, computed as the toolkit does: (E, G)."""
    e = np.asarray(g.errors[metric.error], np.float64).reshape(len(g.est_scores), len(g.gt_visib))
    if metric.normalise == "diameter":
        return e / float(g.diameter)
    if metric.normalise == "width":
        return (REFERENCE_WIDTH_PX / float(g.width)) * e
    return e


def outcomes(
    errors: np.ndarray, gt_visib: np.ndarray, threshold: float, visib_gt_min: float = VISIB_GT_MIN
) -> tuple[np.ndarray, int]:
    """TP / FP / IGNORED of each estimate (rows of ``errors`` (E, G), by decreasing score), and the number
    of GT instances that count (visible ≥ ``visib_gt_min``)."""
    visible = np.asarray(gt_visib, np.float64) >= visib_gt_min  # (G,)
    gt = greedy_match(errors, np.ones(len(visible), bool), threshold)  # (E,)
    kinds = np.full(len(gt), FP, np.int8)
    hit = gt >= 0
    kinds[hit] = np.where(visible[gt[hit]], TP, IGNORED)
    return kinds, int(visible.sum())


def average_precision(tp: np.ndarray, fp: np.ndarray, n_gt: np.ndarray) -> np.ndarray:
    """101-point interpolated AP of ranked estimates, weighted: tp, fp (B, N) cumulative counts in rank
    order, n_gt (B,) GT count > 0. Precision at recall r = the best precision at any recall ≥ r (0 beyond
    the last), averaged over r ∈ {0, 0.01, …, 1}: ``score.calc_ap``. (B,)."""
    B = len(n_gt)
    with np.errstate(invalid="ignore", divide="ignore"):
        rec = tp / np.asarray(n_gt, np.float64)[:, None]
        pre = np.nan_to_num(tp / (tp + fp), nan=0.0, posinf=0.0)
    mrec = np.concatenate([np.zeros((B, 1)), rec, np.ones((B, 1))], axis=1)  # (B, N+2), non-decreasing
    mpre = np.concatenate([np.zeros((B, 1)), pre, np.zeros((B, 1))], axis=1)
    best_after = np.maximum.accumulate(mpre[:, ::-1], axis=1)[:, ::-1]  # (B, N+2) max of mpre[k:]
    # recall points r with r ≤ mrec[k]; those new at k read best_after[k] (the first k with mrec ≥ r)
    reached = np.searchsorted(RECALL_POINTS, mrec, side="right")  # (B, N+2)
    new = np.diff(reached, axis=1, prepend=0)
    return (best_after * new).sum(axis=1) / len(RECALL_POINTS)


@dataclass
class RankedObject:
    """One object at one threshold: its scored estimates over the split, ranked by decreasing score,
    whether each is a TP, the image each is in, and the GT instances that count per image."""

    tp: np.ndarray  # (N,) bool
    image: np.ndarray  # (N,) int, index into the image list
    n_gt: np.ndarray  # (I,) counted GT instances of the object per image

    def ap(self, weights: np.ndarray | None = None) -> np.ndarray:
        """AP of each weighting of the images (B, I) (None: the split as given, B = 1): (B,)."""
        w = np.ones((1, len(self.n_gt))) if weights is None else np.asarray(weights, np.float64)
        step = max(1, _CHUNK // max(1, len(self.tp)))  # draws per pass: (step, N) arrays stay small
        return np.concatenate([self._ap(w[i : i + step]) for i in range(0, len(w), step)])

    def _ap(self, w: np.ndarray) -> np.ndarray:
        we = w[:, self.image]  # (B, N) weight of each estimate's image
        tp = np.cumsum(we * self.tp, axis=1)
        fp = np.cumsum(we * ~self.tp, axis=1)
        n = w @ self.n_gt  # (B,)
        out = np.zeros(len(w))
        ok = n > 0
        if ok.any():
            out[ok] = average_precision(tp[ok], fp[ok], n[ok])
        return out


def rank_objects(
    groups: list[DetectionGroup],
    metric: DetectionMetric,
    threshold: float,
    images: list[tuple[int, int]],
    visib_gt_min: float = VISIB_GT_MIN,
) -> dict[int, RankedObject]:
    """Per object, its estimates at ``threshold`` ranked over the split (equal scores: group order, then
    score order within a group, as the toolkit lists them), IGNORED ones left out."""
    row = {k: i for i, k in enumerate(images)}
    parts: dict[int, list[tuple[np.ndarray, np.ndarray, int]]] = {}
    n_gt: dict[int, np.ndarray] = {}
    for g in groups:
        order = score_order(g.est_scores)  # (E,)
        kinds, n = outcomes(normalised_errors(g, metric)[order], g.gt_visib, threshold, visib_gt_min)
        keep = kinds != IGNORED
        i = row[(g.scene_id, g.im_id)]
        parts.setdefault(g.obj_id, []).append((g.est_scores[order][keep], kinds[keep] == TP, i))
        n_gt.setdefault(g.obj_id, np.zeros(len(images), np.int64))[i] += n
    out = {}
    for obj_id, ps in parts.items():
        scores = np.concatenate([p[0] for p in ps])
        rank = score_order(scores)  # stable: equal scores keep the listing order
        tp = np.concatenate([p[1] for p in ps])[rank]
        image = np.concatenate([np.full(len(p[0]), p[2], np.int64) for p in ps])[rank]
        out[obj_id] = RankedObject(tp, image, n_gt[obj_id])
    return out


@dataclass
class DetectionScores:
    """mAPs under the toolkit's keys, per-object APs per threshold, and bootstrap intervals over images."""

    scores: dict[str, float]  # bop24_mAP_mssd, bop24_mAP_mspd, bop24_mAP_mssd_mm, bop24_mAP, bop25_mAP(_mm)
    per_object: dict[int, dict[str, list[float]]]  # obj_id → metric key → AP per threshold
    n_gt_per_object: dict[int, int]  # counted GT instances (visible ≥ visib_gt_min)
    images: list[tuple[int, int]]  # (scene_id, im_id), sorted
    intervals: dict[str, Interval] = field(default_factory=dict)  # the scores' keys → interval
    ranked: dict[str, list[dict[int, RankedObject]]] = field(default_factory=dict, repr=False)  # for draws


def _maps(
    ranked: dict[str, list[dict[int, RankedObject]]], weights: np.ndarray | None
) -> dict[str, np.ndarray]:
    """Each metric's mAP of each weighting (B,), and the combined keys."""
    b = 1 if weights is None else len(weights)
    out = {}
    for key, per_th in ranked.items():
        total, count = np.zeros(b), np.zeros(b)
        for obj_id in per_th[0]:
            w = np.ones((b, len(per_th[0][obj_id].n_gt))) if weights is None else weights
            counted = (w @ per_th[0][obj_id].n_gt) > 0  # (B,) the object has a GT in the draw
            ap = np.mean([objs[obj_id].ap(w) for objs in per_th], axis=0)  # (B,) mean over thresholds
            total += np.where(counted, ap, 0.0)
            count += counted
        out[f"bop24_mAP_{key}"] = np.divide(total, count, out=np.zeros(b), where=count > 0)
    out["bop24_mAP"] = (out["bop24_mAP_mssd"] + out["bop24_mAP_mspd"]) / 2.0
    out["bop25_mAP"] = out["bop24_mAP_mssd"]
    out["bop25_mAP_mm"] = out["bop24_mAP_mssd_mm"]
    return out


def detection_map(
    groups: list[DetectionGroup],
    visib_gt_min: float = VISIB_GT_MIN,
    draws: int = DRAWS,
    level: float = LEVEL,
    seed: int = 0,
) -> DetectionScores:
    """The BOP24 detection scores of ``groups`` (listed in the toolkit's order: scene, image, object as
    in the targets and GT files); ``draws`` = 0 skips the bootstrap over images."""
    images = sorted({(g.scene_id, g.im_id) for g in groups})
    ranked = {
        m.key: [rank_objects(groups, m, th, images, visib_gt_min) for th in m.thresholds]
        for m in DETECTION_METRICS
    }
    first = ranked[DETECTION_METRICS[0].key][0]
    n_gt = {o: int(r.n_gt.sum()) for o, r in sorted(first.items())}
    if not any(n_gt.values()):
        raise PoseregError(f"no GT instance visible ≥ {visib_gt_min:g} in the targets: no mAP to compute")
    per_object = {
        o: {k: [float(objs[o].ap()[0]) for objs in per_th] for k, per_th in ranked.items()}
        for o, n in n_gt.items()
        if n > 0
    }
    scores = {k: float(v[0]) for k, v in _maps(ranked, None).items()}
    intervals = {}
    if draws > 0:
        drawn = _maps(ranked, image_weights(len(images), draws, seed))
        intervals = {k: _interval(scores[k], drawn[k], level, len(images)) for k in scores}
    return DetectionScores(scores, per_object, n_gt, images, intervals, ranked)


def map_difference(
    a: DetectionScores,
    b: DetectionScores,
    key: str = "bop24_mAP",
    draws: int = DRAWS,
    level: float = LEVEL,
    seed: int = 0,
) -> Interval:
    """``a``'s ``key`` minus ``b``'s, with its interval over the same resampled images for both (paired,
    as :func:`posereg.metrics.bootstrap.ar_difference`); both must be scored on the same images."""
    if a.images != b.images:
        raise PoseregError(
            f"scored on other images ({len(a.images)} against {len(b.images)}): no paired difference"
        )
    w = image_weights(len(a.images), draws, seed)
    drawn = _maps(a.ranked, w)[key] - _maps(b.ranked, w)[key]
    return _interval(a.scores[key] - b.scores[key], drawn, level, len(a.images))
