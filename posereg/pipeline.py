"""The frame-level API behind ``posereg register``: one frame's instances → poses.

:func:`estimate_pose` is one instance: depth + mask + K + model → target cloud → method → pose.
:func:`register_many` is many: one batched method call, each result checked and flagged
(:func:`flag_support`). The dataset export over a BOP split is :mod:`posereg.export`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.clouds import CloudParams, target_cloud
from posereg.methods.base import RegistrationMethod, RegistrationResult, View


def estimate_pose(
    depth_mm: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    model: ObjectModel,
    method: RegistrationMethod,
    params: CloudParams = CloudParams(),
    *,
    init: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    where: str = "instance",
    rgb: np.ndarray | None = None,
) -> RegistrationResult:
    """Pose of ``model`` in one frame. depth_mm: (H, W) mm, 0 = missing; mask: (H, W) bool; K: (3, 3);
    rgb: (H, W, 3) the colour image in the depth frame, if any (the verification then matches colour).

    The result's timings gain 'cloud' (target-cloud construction).
    """
    if mask.shape != depth_mm.shape:
        (h, w), (H, W) = mask.shape[:2], depth_mm.shape[:2]
        raise PoseregError(f"{where}: mask is {w}x{h}, depth is {W}x{H}")
    rng = rng if rng is not None else np.random.default_rng(0)
    t0 = time.perf_counter()
    target = target_cloud(depth_mm, mask, K, model.size, rng, params, where=where)  # (N, 3) mm
    cloud_s = time.perf_counter() - t0
    view = View(depth_mm, mask, K, rgb)
    res = method.register(model, target, init, view)
    _check_finite(res, where)
    res.timings = {"cloud": cloud_s, **res.timings}
    return flag_support(res, view)


# Fewer valid depth pixels than this under the mask and a fit proves little: 16 pixels of table fit any
# pose's surface. Correct GT masks have ≥ 980 (YCB-V) / 203 (LM-O); 1 % of the generated ones have fewer.
MIN_SUPPORT_PX = 100
MIN_MATCHES = 3  # a rigid fit from fewer point matches is not determined


def flag_support(res: RegistrationResult, view: View) -> RegistrationResult:
    """Mark ``res`` unreliable when its view's mask holds fewer than MIN_SUPPORT_PX valid depth pixels (its
    score scaled by the shortfall, n / MIN_SUPPORT_PX, so that it never reads as a confident pose), or when
    an unverified pose (no ``evidence``: not ``+icp``) rests on fewer than MIN_MATCHES matches (score 0)."""
    n = int(np.count_nonzero(view.mask & (view.depth_mm > 0)))
    if n < MIN_SUPPORT_PX:
        res.reliable = False
        res.reason = f"the fit rests on {n} depth pixels (fewer than {MIN_SUPPORT_PX})"
        res.score = float(res.score) * n / MIN_SUPPORT_PX
    elif not res.evidence and res.matches is not None and len(res.matches) < MIN_MATCHES:
        res.reliable = False
        res.reason = f"the pose rests on {len(res.matches)} point matches (fewer than {MIN_MATCHES})"
        res.score = 0.0
    return res


def combined_score(detection_score: float, fit_score: float) -> float:
    """An estimate's score from a detected mask: the detector's confidence times the fit's, so that BOP's
    top-k picks prefer confident detections that also fit (both lie in [0, 1])."""
    return float(np.clip(detection_score, 0.0, 1.0) * fit_score)


def _check_finite(res: RegistrationResult, where: str) -> None:
    if not (np.all(np.isfinite(res.R)) and np.all(np.isfinite(res.t)) and math.isfinite(res.score)):
        raise PoseregError(f"{where}: the method returned a non-finite pose")


def register_many(
    method: RegistrationMethod,
    models: list[ObjectModel],
    clouds: list[np.ndarray],
    views: list[View],
    names: list[str],
    inits: list[np.ndarray | None] | None = None,
) -> list[RegistrationResult | PoseregError]:
    """One batched call; if it fails on bad input, retry one by one so only the bad instance fails.
    ``inits``: (4, 4) initial poses, one per instance (None: the method's own search).

    Each result keeps its method's stage times, plus an equal share of whatever of the call's measured wall
    time those stages do not cover ('other': the batch's own bookkeeping), so an image's time is what the
    call cost, not only what its stages timed."""
    try:
        t0 = time.perf_counter()
        out: list = method.register_batch(models, clouds, inits, views)
        wall = time.perf_counter() - t0
        covered = sum(sum(r.timings.values()) for r in out)
        rest = max(wall - covered, 0.0) / max(len(models), 1)
        for r in out:
            r.timings = {**r.timings, "other": rest} if r.timings else {"register": wall / max(len(out), 1)}
    except PoseregError:
        out = []
        for m, y, i, v, n in zip(models, clouds, inits or [None] * len(models), views, names, strict=True):
            try:
                out.append(method.register(m, y, i, v))
            except PoseregError as e:
                out.append(PoseregError(f"{n}: {e}"))
    for i, (r, n, v) in enumerate(zip(out, names, views, strict=True)):
        if isinstance(r, RegistrationResult):
            try:
                _check_finite(r, n)
                flag_support(r, v)
            except PoseregError as e:
                out[i] = e
    return out


def uses_colour(method: RegistrationMethod, model: ObjectModel | None = None) -> bool:
    """Whether ``method`` reads a view's colour image: a verification (``+icp``) that weighs colour, or a
    method (an ``xyzrgb`` network) that reads colour itself. With ``model``: for that model (the
    verification leaves a model whose colours carry no print to depth)."""
    if getattr(method, "reads_colour", False):
        return True
    config = getattr(method, "config", None)
    if float(getattr(config, "colour_weight", 0.0)) <= 0.0:
        return False
    return model is None or not hasattr(method, "matches_colour") or method.matches_colour(model)
