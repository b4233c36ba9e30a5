"""Follow one object through a sequence of frames: :class:`Tracker`.

The first frame gets the full search (what ``register`` runs: the shipped DCP-MN, 24 rotation hypotheses,
``+icp``). Each later frame starts from the previous pose, as ``register --init`` hands a pose to the
``+icp`` verification: a short ICP of that one start and the verification, with no hypothesis search.
A frame goes back to the full search ("fallback") when the mask has moved away from the previous pose
(the projected model's box overlaps the mask's box by less than :attr:`TrackConfig.min_overlap`) or when
the tracked pose scores below :attr:`TrackConfig.min_score`. Thresholds: docs/EXPERIMENTS.md, session 20.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.clouds import CloudParams
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.pipeline import estimate_pose
from posereg.settings import setting

MODES = ("full", "tracked", "fallback")


@dataclass(frozen=True)
class TrackConfig:
    """When a tracked frame is searched again in full (docs/EXPERIMENTS.md, session 20)."""

    min_score: float = setting(
        0.5,
        "A tracked pose scored (calibrated +icp confidence) below this is searched again in full.",
        flag="--fallback-score",
    )
    min_overlap: float = setting(
        0.3,
        "The previous pose's projected model box against the mask's box (IoU): below this the mask has "
        "moved away from the pose, and the frame is searched in full.",
        flag="--fallback-overlap",
    )

    def __post_init__(self) -> None:
        for name in ("min_score", "min_overlap"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise PoseregError(f"{name} must lie in [0, 1], got {getattr(self, name)}")


@dataclass
class TrackStep:
    """One frame's outcome: the pose, how it was found (:data:`MODES`), why a fallback happened, the box
    overlap of the previous pose with the mask (None on a full frame), and the frame's wall seconds."""

    result: RegistrationResult
    mode: str
    reason: str | None
    overlap: float | None
    seconds: float


def box_overlap(model: ObjectModel, T: np.ndarray, K: np.ndarray, mask: np.ndarray) -> float:
    """Intersection over union of two pixel boxes: the model's vertices projected at pose T (4, 4) (clipped
    to the image) and the mask's (H, W) bool. 0 when either is empty or the model is behind the camera."""
    V = model.vertices[:: max(len(model.vertices) // 2000, 1)] @ T[:3, :3].T + T[:3, 3]  # (≤ 4000, 3) mm
    V = V[V[:, 2] > 1.0]
    vs, us = np.nonzero(mask)
    if len(V) == 0 or len(us) == 0:
        return 0.0
    h, w = mask.shape
    uv = V[:, :2] / V[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]  # (V, 2) px
    a0, a1 = np.clip(uv.min(0), 0, [w, h]), np.clip(uv.max(0), 0, [w, h])
    b0, b1 = np.array([us.min(), vs.min()], float), np.array([us.max() + 1, vs.max() + 1], float)
    inter = np.prod(np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0, None))
    union = np.prod(a1 - a0) + np.prod(b1 - b0) - inter
    return float(inter / union) if union > 0 else 0.0


class FromInit(RegistrationMethod):
    """The given init as the pose, unchanged: what :func:`short_method` verifies (the refinement's coarse
    alignment of its one start is the short ICP)."""

    name = "init"
    default_candidates = 1

    def register(
        self, model: ObjectModel, target: np.ndarray, init: np.ndarray | None = None, view: View | None = None
    ) -> RegistrationResult:
        if init is None:
            raise PoseregError("tracking from the previous pose needs that pose (init)")
        return RegistrationResult.from_pose(np.asarray(init, np.float64), 0.0)


def short_method(colour: bool = True) -> RegistrationMethod:
    """The tracked frames' method: the previous pose verified and refined as ``register``'s ``+icp`` refines
    a method's pose with a view (coarse ICP of that one start, the mask-aware fine alignment, the score)."""
    from dataclasses import replace

    from posereg.methods.config import VerifyConfig
    from posereg.methods.refine import Verified

    config = VerifyConfig() if colour else replace(VerifyConfig(), colour_weight=0.0)
    return Verified(FromInit(), config=config, candidates=1)


class Tracker:
    """Poses of ``model`` frame after frame; :meth:`step` takes one frame (see the module docstring).

    ``full``: the first frame's and a fallback's method (default: register's, the shipped DCP-MN with 24
    hypotheses and ``+icp``); ``short``: the tracked frames' (default :func:`short_method`). Frame k's cloud
    is drawn from a generator seeded by (seed, k), so a sequence run twice gives the same poses.
    """

    def __init__(
        self,
        model: ObjectModel,
        full: RegistrationMethod | None = None,
        short: RegistrationMethod | None = None,
        config: TrackConfig = TrackConfig(),
        params: CloudParams = CloudParams(),
        seed: int = 0,
    ):
        if full is None:
            from posereg.methods.registry import make_method

            full = make_method("dcp-mn", icp="point")
        self.model, self.full = model, full
        self.short = short if short is not None else short_method()
        self.config, self.params, self.seed = config, params, seed
        self.frame = 0
        self.pose: np.ndarray | None = None  # (4, 4) the last frame's pose, model→camera, mm

    def reset(self) -> None:
        """Forget the previous pose: the next frame gets the full search (e.g. after a lost frame)."""
        self.pose = None

    def step(
        self, depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, rgb: np.ndarray | None = None
    ) -> TrackStep:
        """The pose in the next frame: depth_mm (H, W) mm, mask (H, W) bool, K (3, 3), rgb (H, W, 3) or None.
        Raises PoseregError for a frame that cannot be registered at all (then :meth:`reset` is done)."""
        t0 = time.perf_counter()
        k, self.frame = self.frame, self.frame + 1
        where = f"frame {k}"

        def run(method: RegistrationMethod, init: np.ndarray | None) -> RegistrationResult:
            rng = np.random.default_rng([self.seed, k])  # the same cloud for the tracked try and a fallback
            return estimate_pose(
                depth_mm, mask, K, self.model, method, self.params, init=init, rng=rng, where=where, rgb=rgb
            )

        mode, reason, overlap, res = "full", None, None, None
        try:
            if self.pose is not None:
                cfg = self.config
                overlap = box_overlap(self.model, self.pose, K, mask)
                mode = "fallback"
                if overlap < cfg.min_overlap:
                    reason = f"the mask moved off the pose (box overlap {overlap:.2f} < {cfg.min_overlap:g})"
                else:
                    try:
                        res = run(self.short, self.pose)
                    except PoseregError as e:  # the short ICP lost the object: search
                        reason = f"tracking failed ({e})"
                    else:
                        if not res.reliable:
                            reason, res = f"tracked pose unreliable ({res.reason})", None
                        elif res.score < cfg.min_score:
                            reason, res = f"tracked score {res.score:.3f} < {cfg.min_score:g}", None
                        else:
                            mode = "tracked"
            if res is None:
                res = run(self.full, None)
        except PoseregError:
            self.reset()
            raise
        self.pose = res.transformation
        return TrackStep(res, mode, reason, overlap, time.perf_counter() - t0)


@dataclass
class Frame:
    """One frame of a sequence: its id (the BOP im_id, or the frame's number in a folder), its name (for
    messages and overlay files), depth (H, W) mm, mask (H, W) bool, K (3, 3), rgb (H, W, 3) or None, and the
    detector's score when the mask is a detection's (the estimate's score is then scaled by it)."""

    im_id: int
    name: str
    depth_mm: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    rgb: np.ndarray | None = None
    detection_score: float | None = None


def scene_objects(dataset, split: str, scene_id: int) -> list[int]:
    """The obj ids of a BOP scene's first image's GT, in scene_gt order, each once."""
    gts = dataset.scene_gt(split, scene_id)
    if not gts:
        raise PoseregError(f"scene {scene_id} of split '{split}' has no images in scene_gt.json")
    return list(dict.fromkeys(g.obj_id for g in gts[min(gts)]))


@dataclass(frozen=True)
class FrameSource:
    """A frame not read yet: its id, name and the function that reads it (raising PoseregError for a frame
    that cannot be read: a missing depth or mask file loses that frame, not the sequence)."""

    im_id: int
    name: str
    load: Callable[[], Frame]


def bop_frames(dataset, split: str, scene_id: int, obj_id: int, detections=None, colour: bool = True):
    """The frames of ``obj_id`` in a BOP scene (FrameSource list, im_id order): each image's depth, the
    mask_visib of the object's first GT instance (or, with ``detections``, a DetectionIndex, its
    best-scored detection; an image with none is lost) and, with ``colour``, its rgb/ (or gray/) file."""
    cams, gts = dataset.scene_camera(split, scene_id), dataset.scene_gt(split, scene_id)
    ims = [im for im in sorted(gts) if detections is not None or any(g.obj_id == obj_id for g in gts[im])]
    return [
        FrameSource(
            im,
            f"{im:06d}",
            partial(_bop_frame, dataset, split, scene_id, im, obj_id, cams, gts, detections, colour),
        )
        for im in ims
    ]


def _bop_frame(dataset, split, scene_id, im, obj_id, cams, gts, detections, colour) -> Frame:
    """One image of :func:`bop_frames`."""
    from posereg.bop import io
    from posereg.bop.detections import detection_mask
    from posereg.bop.images import read_colour, read_mask

    if im not in cams:
        raise PoseregError(f"scene {scene_id}: image {im} missing from scene_camera.json")
    cam = cams[im]
    depth = dataset.depth(split, scene_id, im, cam)  # (H, W) mm
    io.check_K(cam.K, depth.shape[1], depth.shape[0], f"scene {scene_id} image {im} cam_K")
    score = None
    if detections is None:
        gi = next(i for i, g in enumerate(gts[im]) if g.obj_id == obj_id)
        mask = read_mask(dataset.mask_path(split, scene_id, im, gi), depth.shape)
    else:
        found = detections.of(scene_id, im, obj_id)
        if not found:
            raise PoseregError(f"image {im}: no detection of obj {obj_id} in {detections.path}")
        k, det = found[0]
        mask, score = detection_mask(det, depth.shape, f"{detections.path}: detection {k}"), det.score
    rgb_path = dataset.colour_path(split, scene_id, im) if colour else None
    rgb = None if rgb_path is None else read_colour(rgb_path, depth.shape)
    return Frame(im, f"{im:06d}", depth, mask, cam.K, rgb, score)


DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class FrameFiles:
    """One frame of a folder sequence: FOLDER/depth/STEM.*, FOLDER/mask/STEM.png or
    FOLDER/detections/STEM.json, and FOLDER/rgb/STEM.* when there is one."""

    im_id: int
    stem: str
    depth: Path
    mask: Path
    rgb: Path | None


def folder_frames(folder: Path) -> list[FrameFiles]:
    """Every frame of a folder sequence, in name order, each with its mask (or detections) file; checked
    before any work: a frame without one is one line naming the file it lacks."""
    from posereg.errors import input_error

    depth_dir = folder / "depth"
    if not depth_dir.is_dir():
        raise input_error(
            folder, "has no depth/ folder (a sequence folder holds depth/, mask/ or detections/)"
        )
    files = sorted(p for p in depth_dir.iterdir() if p.suffix.lower() in DEPTH_SUFFIXES and p.is_file())
    if not files:
        raise input_error(depth_dir, f"holds no depth frames ({', '.join(DEPTH_SUFFIXES)})")
    out = []
    for n, p in enumerate(files):
        masks = [folder / "mask" / f"{p.stem}.png", folder / "detections" / f"{p.stem}.json"]
        mask = next((m for m in masks if m.is_file()), None)
        if mask is None:
            raise input_error(p, f"frame has no mask ({masks[0]}) nor detections ({masks[1]})")
        rgb = next((r for s in RGB_SUFFIXES if (r := folder / "rgb" / f"{p.stem}{s}").is_file()), None)
        out.append(FrameFiles(int(p.stem) if p.stem.isdigit() else n, p.stem, p, mask, rgb))
    return out


def read_folder_frame(
    files: FrameFiles, K: np.ndarray, depth_scale: float, depth_units: str | None, obj_id: int | None
) -> Frame:
    """A folder frame's arrays: depth in mm (:func:`posereg.bop.images.read_depth_file`), the mask PNG or the
    detections file's best-scored detection (of ``obj_id`` when given), the colour image if any."""
    from posereg.bop.detections import detection_mask, read_detections
    from posereg.bop.images import read_colour, read_depth_file, read_mask
    from posereg.errors import input_error

    depth, _, _ = read_depth_file(files.depth, depth_scale, depth_units)
    score = None
    if files.mask.suffix == ".json":
        dets = [d for d in read_detections(files.mask) if obj_id is None or d.obj_id == obj_id]
        if not dets:
            raise input_error(files.mask, "no detection" + ("" if obj_id is None else f" of obj {obj_id}"))
        best = max(dets, key=lambda d: d.score)
        mask, score = detection_mask(best, depth.shape, f"{files.mask}: best detection"), best.score
    else:
        mask = read_mask(files.mask, depth.shape)
    rgb = read_colour(files.rgb, depth.shape) if files.rgb is not None else None
    return Frame(files.im_id, files.stem, depth, mask, K, rgb, score)


def track(tracker: Tracker, sources: Iterable[FrameSource], force: bool = False):
    """Run ``tracker`` over ``sources``, yielding (source, Frame or None, TrackStep or the PoseregError that
    lost the frame). A frame that cannot be read, or whose masked depth cannot show the model
    (geometry.plausibility) unless ``force``, is lost; a lost frame resets the tracker, so the next one is
    searched in full."""
    from posereg.geometry.plausibility import implausible

    for src in sources:
        f = None
        try:
            f = src.load()
            if not f.mask.any():
                raise PoseregError(f"frame {f.name}: the mask is empty")
            if not force and (bad := implausible(f.depth_mm, f.mask, f.K, tracker.model.diameter)):
                raise PoseregError(f"frame {f.name}: {bad[1]} (--force registers anyway)")
            yield src, f, tracker.step(f.depth_mm, f.mask, f.K, f.rgb)
        except PoseregError as e:
            tracker.reset()
            yield src, f, e
