"""One interface for every registration method (learned and classical), as Open3D's pipelines.

A method takes the object model, a target cloud in the camera frame (mm), an optional initial pose
and, optionally, the :class:`View` the cloud was cut from, and returns a :class:`RegistrationResult`
(model→camera pose in mm, a score, the matches it used, timings). Methods are swappable and compose
with ICP refinement, which is the one that reads the view (methods/refine.py).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.transforms import cube_group

HYPOTHESES = (1, 24)  # rotation hypotheses a method may start from


def hypothesis_rotations(n: int) -> np.ndarray:
    """(n, 3, 3): the identity for 1, the cube group for 24 (every rotation lies within 62.8° of one)."""
    if n == 1:
        return np.eye(3)[None]
    if n == 24:
        return cube_group()
    raise PoseregError(f"hypotheses must be one of {HYPOTHESES}, got {n}")


FRONT_OFFSET_REL = 0.2  # × diameter: how far behind the target centroid the model centre is put


def centre_behind(target: np.ndarray, diameter: float, rel: float = FRONT_OFFSET_REL) -> np.ndarray:
    """Where a start puts the model centre (3,), camera frame, mm: the centroid of the target (N, 3) pushed
    ``rel``·diameter further along the viewing ray.

    A view shows the surface facing the camera, whose centroid lies in front of the object's centre: centroid
    on centroid puts the model too near the camera. Measurements: docs/EXPERIMENTS.md, "Design notes moved
    from the code".
    """
    c = np.asarray(target, np.float64).mean(0)  # (3,)
    return c + rel * diameter * c / max(float(np.linalg.norm(c)), 1e-9)


def hypothesis_starts(rotations: np.ndarray, centre: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Model→camera poses (H, 4, 4) turning the model by each rotation (H, 3, 3) about its point ``centre``
    (3,) (model frame, mm) and putting that point ``at`` (3,) (camera frame, mm): where ICP starts."""
    starts = np.tile(np.eye(4), (len(rotations), 1, 1))  # (H, 4, 4)
    starts[:, :3, :3] = rotations
    starts[:, :3, 3] = np.asarray(at, np.float64) - rotations @ np.asarray(centre, np.float64)
    return starts


def placed_starts(
    rotations: np.ndarray,
    model_centre: np.ndarray,
    target: np.ndarray,
    diameter: float,
    rel: float = FRONT_OFFSET_REL,
) -> np.ndarray:
    """Where every method starts from rotation hypotheses (H, 3, 3) without an init: the model turned by
    each about ``model_centre`` (3,) (model frame, mm) and that point put :func:`centre_behind` the target
    (N, 3) → model→camera poses (H, 4, 4).

    ``model_centre`` is the centroid of the model points the method itself works with, which the caller
    names: a learned method's source cloud (the points the network sees), ``icp``'s dense surface samples
    (what it aligns to). Both estimate the surface's centroid but are drawn differently, so they differ by a
    fraction of a millimetre; each method keeps its own so that its poses do not change.
    """
    return hypothesis_starts(rotations, model_centre, centre_behind(target, diameter, rel))


@dataclass(frozen=True)
class View:
    """The depth image a target cloud was cut from. The cloud holds only the mask's pixels; the view lets a
    verification also see where the object is *not*: a pose whose model sticks out of the mask in front
    of what the camera saw is wrong even when every target point lies on the model."""

    depth_mm: np.ndarray  # (H, W) mm, 0 = missing
    mask: np.ndarray  # (H, W) bool, the instance's visible pixels
    K: np.ndarray  # (3, 3) camera intrinsics
    # (H, W, 3) the colour image in the depth frame (uint8 RGB, or floats in [0, 1]), if there is one: the
    # verification then also matches the model's colours (methods/refine.py); None = depth only
    rgb: np.ndarray | None = None

    def __post_init__(self) -> None:
        depth, mask, K = np.shape(self.depth_mm), np.shape(self.mask), np.shape(self.K)
        if len(depth) != 2 or mask != depth or K != (3, 3):
            raise PoseregError(f"view: depth {depth}, mask {mask} and K {K} do not fit together")
        if self.rgb is not None and np.shape(self.rgb) != (*depth, 3):
            raise PoseregError(f"view: the colour image is {np.shape(self.rgb)}, the depth {depth}")


@dataclass
class RegistrationResult:
    """Outcome of registering a model to a target cloud.

    ``score`` is the method's confidence in the pose, in [0, 1], higher is better: what a results CSV's
    score column carries (times the detector's, with detected masks), comparable within one method only.
    Every method reports its ``fitness`` (:meth:`from_pose`'s default), except a bare learned method, which
    reports its network's confidence (the mean kept match probability of the chosen hypothesis; fitness,
    then confidence, is how it ranks its hypotheses). ICP refinement (``+icp``) reports the fitness of the
    refined pose whatever the inner method.
    """

    R: np.ndarray  # (3, 3) model→camera rotation
    t: np.ndarray  # (3,) model→camera translation, mm
    score: float  # confidence in [0, 1], higher is better (see above)
    matches: np.ndarray | None = None  # (K, 2) int [source index, target index], if the method matches
    # (K, 2, 3) mm: [source point (model frame), target point (camera frame)] of each match
    match_points: np.ndarray | None = None
    fitness: float | None = None  # inlier fraction of the target (Open3D's definition), if known
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage, e.g. network, icp
    # (H, 4, 4) model→camera poses the method also considered, best first by its own ranking (the first is
    # the pose above): e.g. one per rotation hypothesis; refinement may verify several (methods/refine.py)
    candidates: np.ndarray | None = None
    # False when the pose cannot be stood behind whatever its fit (e.g. too few depth pixels): ``reason`` says
    # why, and ``score`` is then scaled down so that it never reads as a confident pose
    reliable: bool = True
    reason: str | None = None
    # what the method's confidence was computed from, each term by name (methods/refine.py's _evidence)
    evidence: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_pose(
        cls, T: np.ndarray, fitness: float, score: float | None = None, **fields: Any
    ) -> RegistrationResult:
        """The result at the 4×4 model→camera pose ``T`` (R, t copied); ``score`` defaults to ``fitness``."""
        T = np.asarray(T)
        score = fitness if score is None else score
        return cls(R=T[:3, :3].copy(), t=T[:3, 3].copy(), score=score, fitness=fitness, **fields)

    @property
    def transformation(self) -> np.ndarray:
        """4×4 model→camera matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


class RegistrationMethod(ABC):
    """Base class: implement :meth:`register`; override :meth:`register_batch` to batch."""

    name: str = "method"
    # how many of its ranked candidates ``+icp`` verifies unless told (methods/refine.py): PPF's first 24
    # pose clusters; learned methods and ``icp --hypotheses 24`` set their own
    default_candidates: int = 24
    # whether the method itself reads a view's colour image (an "xyzrgb" network: methods/learned.py), so
    # that a caller hands it the image even where no verification weighs colour
    reads_colour: bool = False

    @abstractmethod
    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        """model: the object (mm); target: (N, 3) camera-frame points (mm); init: optional 4×4 pose;
        view: the image the target came from, if known (only verification uses it)."""

    def register_batch(
        self,
        models: Sequence[ObjectModel],
        targets: Sequence[np.ndarray],
        inits: Sequence[np.ndarray | None] | None = None,
        views: Sequence[View | None] | None = None,
    ) -> list[RegistrationResult]:
        """Register many pairs; the default loops, learned methods run one batched forward pass."""
        inits = inits if inits is not None else [None] * len(models)
        views = views if views is not None else [None] * len(models)
        return [self.register(m, y, i, v) for m, y, i, v in zip(models, targets, inits, views, strict=True)]
