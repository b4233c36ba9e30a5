"""How sure an average recall is: a bootstrap over test images, and the paired difference of two methods.

A split's recall is Σ tp / Σ n over its images (metrics/recall.py), so resampling images with replacement
and recomputing the recalls gives the spread one would see on another draw of images like these. Images,
not instances, are resampled: the instances of one image share its view, lighting and occluders, and
their errors go together. Two methods scored on the same images are compared *paired* (the same resampled
images for both), which cancels what the images have in common: a difference inside the noise of either
AR alone can still be told apart paired. Percentile intervals, as a benchmark table needs, not a
hypothesis test. The draw of each instance's cloud is a variance this does not see (docs/EXPERIMENTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from posereg.errors import PoseregError
from posereg.metrics.protocol import BOP_METRICS
from posereg.metrics.recall import ImageCounts

if TYPE_CHECKING:
    from posereg.metrics.evaluate import Scores

DRAWS = 2000  # resamples: enough that the interval's ends barely move between seeds
# --draws' range: fewer leave a 95 % interval's 2.5 % tails a handful of draws; more cost (draws, images)
# floats (20000 × 1000 images: 160 MB) and move the ends no further
DRAWS_RANGE = (100, 20000)
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A value on the data as given and its bootstrap percentile interval."""

    value: float
    low: float
    high: float
    level: float
    n_images: int

    def __str__(self) -> str:
        return f"{self.value:.3f} [{self.low:.3f}, {self.high:.3f}]"

    def signed(self, bounds_only: bool = False) -> str:
        """A difference as text, signs shown: '+0.013 [-0.002, +0.029]' (or just the bracket)."""
        bounds = f"[{self.low:+.3f}, {self.high:+.3f}]"
        return bounds if bounds_only else f"{self.value:+.3f} {bounds}"

    @property
    def verdict(self) -> str:
        """What a paired difference says: 'ahead' or 'behind' when its interval excludes 0."""
        if self.n_images < 2:
            return "one image: no interval"
        return "ahead" if self.low > 0 else "behind" if self.high < 0 else "not told apart"


def image_weights(n_images: int, draws: int, seed: int) -> np.ndarray:
    """(draws, n_images): how often each image is drawn in each resample of n_images with replacement."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n_images, size=(draws, n_images))  # (B, I) drawn image indices
    weights = np.zeros((draws, n_images))
    np.add.at(weights, (np.arange(draws)[:, None], picks), 1.0)
    return weights


def average_recall(counts: dict[str, ImageCounts], weights: np.ndarray) -> np.ndarray:
    """AR (mean of the VSD, MSSD and MSPD average recalls) of each weighting of the images: weights
    (B, I) → (B,). Unit weights give the split's AR exactly; a resample with no valid instance gives 0."""
    out = np.zeros(len(weights))
    for m in BOP_METRICS:
        c = counts[m]
        tp = np.tensordot(weights, c.tp, axes=1)  # (B, T) — VSD: (B, T_τ, T)
        n = weights @ c.n  # (B,)
        per_draw = tp.reshape(len(weights), -1).mean(1)  # (B,) mean matched count over thresholds
        out += np.divide(per_draw, n, out=np.zeros_like(per_draw), where=n > 0)
    return out / len(BOP_METRICS)


def _counts(s: Scores) -> dict[str, ImageCounts]:
    missing = [m for m in BOP_METRICS if m not in s.image_counts]
    if missing:
        raise PoseregError(f"{s.method}: no AR interval without {', '.join(missing)} (not computed)")
    return s.image_counts


def _interval(values: np.ndarray, draws: np.ndarray, level: float, n_images: int) -> Interval:
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(values), float(lo), float(hi), level, n_images)


def ar_interval(s: Scores, draws: int = DRAWS, level: float = LEVEL, seed: int = 0) -> Interval:
    """AR of ``s`` and its percentile interval over ``draws`` resamples of its test images."""
    counts = _counts(s)
    n_images = len(counts[BOP_METRICS[0]].images)
    ar = average_recall(counts, np.ones((1, n_images)))[0]
    return _interval(ar, average_recall(counts, image_weights(n_images, draws, seed)), level, n_images)


def ar_difference(a: Scores, b: Scores, draws: int = DRAWS, level: float = LEVEL, seed: int = 0) -> Interval:
    """AR(a) − AR(b) and its interval, both resampled on the same images (they must be scored on the same
    targets: a paired comparison of methods that saw different images means nothing)."""
    ca, cb = _counts(a), _counts(b)
    images = ca[BOP_METRICS[0]].images
    if images != cb[BOP_METRICS[0]].images or any(not np.array_equal(ca[m].n, cb[m].n) for m in BOP_METRICS):
        raise PoseregError(f"{a.method} and {b.method} were not scored on the same targets: not paired")
    ones = np.ones((1, len(images)))
    value = average_recall(ca, ones)[0] - average_recall(cb, ones)[0]
    w = image_weights(len(images), draws, seed)
    return _interval(value, average_recall(ca, w) - average_recall(cb, w), level, len(images))
