"""Does a frame's masked depth fit the object at all? Checks made before registration.

A wrong depth scale, wrong intrinsics, a model in cm or m, or a wrong mask (inverted, tiny, another
object's) all give a pose with a good fit to the wrong cloud. Each shows as a size that disagrees with
the model's diameter by a factor a correct frame does not reach (the bounds leave 1.5–4× of margin on the
shared YCB-V and LM-O frames and the generated splits: docs/EXPERIMENTS.md, session 19).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg.geometry.clouds import backproject

UNITS = "check the depth scale, the intrinsics and the model's units (mm)"  # ends every reason


@dataclass(frozen=True)
class PlausibilityConfig:
    """Bounds of the checks, as ratios to the model's diameter d."""

    min_distance: float = 0.4  # median depth ≥ 0.4 d (good frames: ≥ 1.37 d)
    max_spread: float = 3.0  # the masked points' interquartile extent ≤ 3 d (good frames: 0.06–2.0)
    min_spread: float = 0.015  # … and ≥ 0.015 d
    max_mask: float = 2.0  # √(mask area) ≤ 2 × the object's expected image size f·d/z (good: 0.12–0.96)
    min_mask: float = 0.05  # … and ≥ 0.05 × it


def implausible(
    depth_mm: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    diameter: float,
    cfg: PlausibilityConfig = PlausibilityConfig(),
) -> tuple[str, str] | None:
    """Why the masked depth (H, W) mm, mask (H, W) bool and K (3, 3) cannot show an object of ``diameter``
    mm → (the input at fault, "depth" or "mask"; one phrase naming the likely cause), or None when they
    can (or too few pixels to tell).

    >>> depth, everything = np.full((480, 640), 800.0), np.ones((480, 640), bool)
    >>> implausible(depth, everything, np.diag([600.0, 600.0, 1.0]), 100.0)[0]  # an inverted mask
    'mask'
    """
    pts = backproject(depth_mm, mask, K)  # (P, 3) mm
    if len(pts) < 3 or not diameter > 0:
        return None
    d = float(diameter)
    z = float(np.median(pts[:, 2]))
    units = UNITS
    if z < cfg.min_distance * d:
        near = f"nearer than {cfg.min_distance:g}× the model's diameter ({d:.0f} mm)"
        return "depth", f"the masked depth is {z:.3g} mm away, {near}: {units}"
    expected = float(np.sqrt(K[0, 0] * K[1, 1])) * d / z  # px: the object's diameter seen at depth z
    area = int(np.count_nonzero(mask))
    ratio = np.sqrt(area) / expected
    if not cfg.min_mask <= ratio <= cfg.max_mask:
        seen = f"an object of {d:.0f} mm at {z:.0f} mm spans about {expected:.0f} px across"
        return (
            "mask",
            f"the mask covers {area} px, where {seen} ({ratio:.2g}×): a wrong or inverted mask, or {units}",
        )
    lo, hi = np.percentile(pts, [25, 75], axis=0)  # (3,) each
    spread = float(np.linalg.norm(hi - lo)) / d
    if not cfg.min_spread <= spread <= cfg.max_spread:
        what = f"the masked points' interquartile extent is {spread:.2g}× the model's diameter ({d:.0f} mm)"
        return "depth", f"{what}: a mask that spills onto the background, or {units}"
    return None
