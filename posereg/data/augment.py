"""Training augmentation (docs/DESIGN.md §5) and the limited-range variant used by the CPU curriculum.

Both rotate the source about the model origin and the target about its centroid c, and update the GT pose
so that target ≈ R' source + t' still holds: source' = A x, target' = B (y − c) + c ⇒ R' = B R Aᵀ,
t' = B (t − c) + c. ``max_rotation_deg >= 180``: the official recipe, A and B independent Euler-zyx
rotations, each angle uniform in [0, π/2] (with the data's own GT rotation the relative rotation covers the
full range). ``max_rotation_deg < 180``: A uniform on SO(3) (every source orientation is seen), B such that
R' is a random rotation of angle ≤ ``max_rotation_deg``; such a network covers SO(3) at test time through
the 24 cube-group hypotheses (every rotation is within 62.8° of one; :mod:`posereg.methods.learned`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg.geometry.transforms import euler_zyx, random_rotation


@dataclass(frozen=True)
class RotationSchedule:
    """Curriculum on the relative rotation range: ``start`` → ``end`` degrees linearly over ``ramp_steps``."""

    start: float = 180.0
    end: float = 180.0
    ramp_steps: int = 0

    def at(self, step: int) -> float:
        if self.ramp_steps <= 0 or step >= self.ramp_steps:
            return float(self.end)
        return float(self.start + (self.end - self.start) * step / self.ramp_steps)


def _official_rotation(rng: np.random.Generator) -> np.ndarray:
    z, y, x = rng.uniform(0.0, np.pi / 2, size=3)
    return euler_zyx(z, y, x)


def augment_pair(
    source: np.ndarray,
    target: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    rng: np.random.Generator,
    max_rotation_deg: float = 180.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """source (M, 3), target (N, 3), GT R (3, 3), t (3,) with target ≈ R source + t → augmented copies."""
    if max_rotation_deg >= 180.0:
        A, B = _official_rotation(rng), _official_rotation(rng)
    else:
        A = random_rotation(rng)
        delta = random_rotation(rng, max_rotation_deg)
        B = delta @ A @ R.T  # so that B R Aᵀ = delta
    c = target.mean(0)  # (3,)
    src = source @ A.T  # (M, 3)
    tgt = (target - c) @ B.T + c  # (N, 3)
    R_new = B @ R @ A.T
    t_new = B @ (t - c) + c
    return src, tgt, R_new, t_new
