"""One image of an export: its instances (GT masks or detections), their target clouds, ready for the
batched registration; and the checks a split's colour images and detections pass before any work."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.detections import DetectionIndex, detection_mask
from posereg.bop.images import read_colour, read_image, read_mask
from posereg.bop.types import ObjectModel, Target
from posereg.bop.walk import Failure, SceneFiles, pick_instances
from posereg.errors import PoseregError, input_error
from posereg.geometry.clouds import CloudParams, target_cloud
from posereg.geometry.plausibility import implausible
from posereg.methods.base import View

if TYPE_CHECKING:
    from posereg.export import ExportOptions


@dataclass(frozen=True)
class Instance:
    """One instance to register: its image, object, index in scene_gt (= mask file index; -1 when the mask
    is a detection's), rank among its target's instances, and the detection's index in its file (or -1)."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_index: int
    rank: int = 0
    detection: int = -1

    def __str__(self) -> str:
        which = f"detection {self.detection}" if self.detection >= 0 else f"gt {self.gt_index}"
        return f"scene {self.scene_id} image {self.im_id} obj {self.obj_id} ({which})"


@dataclass(frozen=True)
class WorkItem:
    """One instance ready for registration: its target cloud and the view it was cut from."""

    instance: Instance
    cloud: np.ndarray  # (N, 3) mm
    cloud_s: float  # seconds the cloud took
    view: View


@dataclass
class Prepared:
    """An image's instances with their target clouds, ready for registration."""

    scene_id: int
    im_id: int
    items: list[WorkItem]
    failures: list[Failure]
    n_targets: int
    targets: list[Target] = field(default_factory=list)


def instance_seed(seed: int, inst: Instance) -> np.random.Generator:
    """A generator per instance, so clouds do not depend on order, workers or resumption; by rank within
    its target, not by GT index, so a detection and the GT mask it equals give the same cloud."""
    return np.random.default_rng([seed, inst.scene_id, inst.im_id, inst.obj_id, inst.rank])


def masks_of(
    dataset: BopDataset,
    split: str,
    t: Target,
    gts: list,
    infos: list | None,
    detections: DetectionIndex | None,
    shape: tuple[int, int],
) -> tuple[list[tuple[Instance, Callable[[], np.ndarray]]], Failure | None]:
    """The instances of target ``t`` with a loader of each one's mask: the GT instances' mask_visib, or the
    target's detections above the minimum score, best first (none: a reported failure, not a guess)."""
    sid, im, obj = t.scene_id, t.im_id, t.obj_id
    if detections is None:
        picked = pick_instances(gts, infos, obj, t.inst_count)
        if not picked:
            return [], Failure(sid, im, obj, -1, f"obj {obj} has no GT instance in this image")
        return [
            (
                Instance(sid, im, obj, gi, rank),
                lambda gi=gi: read_mask(dataset.mask_path(split, sid, im, gi), shape),
            )
            for rank, gi in enumerate(picked)
        ], None
    found = detections.of(sid, im, obj)
    if not found:
        return [], Failure(sid, im, obj, -1, f"obj {obj}: no detection{detections.above}")
    out = []
    for rank, (k, det) in enumerate(found):
        where = f"{detections.path}: detection {k}"
        out.append(
            (Instance(sid, im, obj, -1, rank, k), lambda det=det, w=where: detection_mask(det, shape, w))
        )
    return out, None


def prepare_image(
    dataset: BopDataset,
    split: str,
    files: SceneFiles,
    targets: list[Target],
    models: Callable[[int], ObjectModel],
    params: CloudParams,
    opts: ExportOptions,
    detections: DetectionIndex | None = None,
) -> Prepared:
    """Load depth, masks and models of one image and build every instance's target cloud; with
    ``opts.colour`` also the image's rgb/ (or gray/) file, when it has one."""
    sid, im = targets[0].scene_id, targets[0].im_id
    prep = Prepared(sid, im, [], [], len(targets), list(targets))
    try:
        cams, gts = files.camera(sid), files.gt(sid)
        if im not in cams:
            raise PoseregError(f"scene {sid}: image {im} missing from scene_camera.json")
        if im not in gts:
            raise PoseregError(f"scene {sid}: image {im} missing from scene_gt.json")
        cam = cams[im]
        depth = dataset.depth(split, sid, im, cam)  # (H, W) mm
        io.check_K(cam.K, depth.shape[1], depth.shape[0], f"scene {sid} image {im} cam_K")
        infos = (files.gt_info(sid) or {}).get(im)
        rgb_path = dataset.colour_path(split, sid, im) if opts.colour else None
        rgb = None if rgb_path is None else read_colour(rgb_path, depth.shape)  # (H, W, 3)
    except PoseregError as e:
        depth_path = dataset.image_path(split, sid, im, "depth")
        missing = None if depth_path.is_file() else str(depth_path)
        prep.failures += [Failure(sid, im, t.obj_id, -1, str(e), missing=missing) for t in targets]
        return prep
    for t in targets:
        instances, missing = masks_of(dataset, split, t, gts[im], infos, detections, depth.shape)
        if missing is not None:
            prep.failures.append(missing)
        for inst, load_mask in instances:
            try:
                model = models(t.obj_id)
                mask = load_mask()  # (H, W) bool
                if not opts.force and (bad := implausible(depth, mask, cam.K, model.diameter)) is not None:
                    raise PoseregError(f"{inst}: {bad[1]}")
                t0 = time.perf_counter()
                y = target_cloud(
                    depth, mask, cam.K, model.size, instance_seed(opts.seed, inst), params, where=str(inst)
                )
                prep.items.append(WorkItem(inst, y, time.perf_counter() - t0, View(depth, mask, cam.K, rgb)))
            except PoseregError as e:
                mask_path = dataset.mask_path(split, sid, im, inst.gt_index) if inst.gt_index >= 0 else None
                missing = str(mask_path) if mask_path is not None and not mask_path.is_file() else None
                fail = Failure(sid, im, t.obj_id, inst.gt_index, str(e), inst.detection, missing)
                prep.failures.append(fail)
    return prep


def chunks(images: Iterator[Prepared], batch_size: int) -> Iterator[list[Prepared]]:
    """Whole images grouped until they hold at least ``batch_size`` instances."""
    chunk: list[Prepared] = []
    n = 0
    for p in images:
        chunk.append(p)
        n += len(p.items)
        if n >= batch_size:
            yield chunk
            chunk, n = [], 0
    if chunk:
        yield chunk


def has_colour(dataset: BopDataset, split: str) -> bool:
    """Whether any scene of the split has an rgb/ or gray/ folder (then images are read with the depth)."""
    d = dataset.split_dir(split)
    return any((s / k).is_dir() for s in d.iterdir() if s.is_dir() for k in ("rgb", "gray"))


def check_colour(dataset: BopDataset, split: str, targets: list[Target]) -> None:
    """The first target image's colour file is in its depth frame (same size), checked before any work: a
    split whose rgb/ is of another camera is one line, not a failure per image."""
    for t in targets[:1]:
        rgb_path = dataset.colour_path(split, t.scene_id, t.im_id)
        depth_path = dataset.image_path(split, t.scene_id, t.im_id, "depth")
        if rgb_path is not None and depth_path.is_file():
            read_colour(rgb_path, read_image(depth_path).shape[:2])


def check_detections(index: DetectionIndex, files: SceneFiles) -> None:
    """Every detection names an image of the split and holds a decodable RLE of that image's size (checked
    before any work: a bad detections file is a one-line error, not a run of failures)."""
    dataset, split = files.dataset, files.split
    scenes = set(dataset.scene_ids(split))
    for k, d in enumerate(index.detections):
        if d.scene_id not in scenes:
            raise input_error(index.path, f"detection {k}: scene {d.scene_id} is not in split '{split}'")
        cam = files.camera(d.scene_id).get(d.im_id)
        if cam is None:
            raise input_error(index.path, f"detection {k}: scene {d.scene_id} has no image {d.im_id}")
        width = int(cam.width or dataset.preset.image_size[0])
        height = int(cam.height or dataset.preset.image_size[1])
        if d.size != (height, width):
            raise input_error(
                index.path, f"detection {k}: mask is {d.size[1]}x{d.size[0]}, the image {width}x{height}"
            )
        try:
            d.mask()
        except PoseregError as e:
            raise input_error(index.path, f"detection {k}: bad RLE ({e})") from None
