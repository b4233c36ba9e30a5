"""Build the sample cache of one BOP split: (source pool, target cloud, GT pose, ids, diameter) per instance.

One *instance* is one GT entry of one image (its ``mask_visib`` PNG). Test splits use the targets of
``test_targets_bop19.json`` when there is one (the listed objects, all their GT instances in the listed
images); other splits every GT instance, minus the docs/DESIGN.md §5 skip rules when ``train_filter`` is on.
An unusable instance (unknown obj_id, missing, unreadable or empty mask, too few valid depth points,
unreadable depth) becomes a :class:`~posereg.bop.walk.Failure` with its reason: nothing is dropped
silently, one bad file never stops the run. Target clouds are seeded by ``(seed, scene_id, im_id,
gt_index)``, source pools by ``(seed, obj_id)``, so the cache does not depend on ``workers``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.images import read_depth, read_mask
from posereg.bop.types import Camera, GTInfo, GTPose, ObjectModel
from posereg.bop.walk import Failure, SceneFiles
from posereg.data.cache import PairCache
from posereg.errors import PoseregError, input_error
from posereg.fsutil import write_json
from posereg.geometry.clouds import CloudParams, source_pool, target_cloud

__all__ = [
    "MIN_PX_COUNT_VALID",
    "TRAIN_VISIB_MIN",
    "REASONS",
    "PrepareReport",
    "build_cache",
    "resolve_split",
    "save_report",
]

# docs/DESIGN.md §5: training samples below these are skipped.
MIN_PX_COUNT_VALID = 2000
TRAIN_VISIB_MIN = 0.5

# Why an instance was skipped (the keys are what reports and tables show).
REASONS: dict[str, str] = {
    "image_missing": "a test target names an image that is not in the split",
    "no_gt": "a test target's object has no GT entry in its image",
    "unknown_obj_id": "obj_id not in models_info.json",
    "px_count_valid": f"training rule: px_count_valid < {MIN_PX_COUNT_VALID}",
    "visib_fract": f"training rule: visib_fract < {TRAIN_VISIB_MIN}",
    "bad_depth": "depth image missing, not 16-bit, or all zero",
    "missing_mask": "mask_visib PNG not found",
    "bad_mask": "mask_visib PNG unreadable or of another size than the depth",
    "empty_mask": "mask_visib is empty",
    "few_points": "too few valid depth points inside the mask",
}

# Independent RNG streams under one seed.
_POOL_STREAM = 1
_TARGET_STREAM = 2


@dataclass
class PrepareReport:
    """What ``build_cache`` kept and skipped."""

    dataset: str
    split: str
    n_images: int = 0
    kept_by_object: dict[int, int] = field(default_factory=dict)
    skipped: list[Failure] = field(default_factory=list)

    @property
    def kept(self) -> int:
        return sum(self.kept_by_object.values())

    @property
    def skipped_by_reason(self) -> dict[str, int]:
        """Counts per reason, in the order of REASONS."""
        c = Counter(s.kind for s in self.skipped)
        return {r: c[r] for r in REASONS if c[r]}

    def summary(self) -> dict:
        """JSON-ready counts (stored in the cache's meta.json)."""
        return {
            "n_images": self.n_images,
            "kept": self.kept,
            "kept_by_object": {str(o): n for o, n in sorted(self.kept_by_object.items())},
            "skipped": len(self.skipped),
            "skipped_by_reason": self.skipped_by_reason,
        }


@dataclass(frozen=True)
class _Instance:
    gt_index: int
    obj_id: int
    mask_path: Path
    object_size: float  # mm, the outlier cut of docs/DESIGN.md §2


@dataclass(frozen=True)
class _ImageJob:
    scene_id: int
    im_id: int
    depth_path: Path
    camera: Camera
    instances: tuple[_Instance, ...]


@dataclass(frozen=True)
class _Kept:
    gt_index: int
    target: np.ndarray  # (N, 3) float32, mm, camera frame


def resolve_split(dataset: BopDataset, split: str) -> BopDataset:
    """The dataset holding ``split``: LM-O's training split is in the sibling LM root (``ROOT/../lm``)."""
    if (dataset.root / split).is_dir():
        return dataset
    train_ds = dataset.preset.train_dataset
    if train_ds and split in dataset.preset.train_splits:
        sibling = dataset.root.parent / train_ds
        if (sibling / split).is_dir():
            return BopDataset(sibling, train_ds)
        raise input_error(
            dataset.root / split,
            f"split '{split}' not found; {dataset.name} trains on {sibling / split}, also absent",
        )
    dataset.split_dir(split)  # raises "split not found"
    return dataset


def _process_image(job: _ImageJob, params: CloudParams, seed: int) -> list[_Kept | Failure]:
    """Target clouds of every instance of one image (runs in a worker process when workers ≥ 1)."""

    def skip(inst: _Instance, reason: str, detail: str) -> Failure:
        return Failure(job.scene_id, job.im_id, inst.obj_id, inst.gt_index, detail, kind=reason)

    try:
        depth = read_depth(job.depth_path, job.camera.depth_scale)  # (H, W) mm
    except PoseregError as e:
        return [skip(inst, "bad_depth", str(e)) for inst in job.instances]
    out: list[_Kept | Failure] = []
    for inst in job.instances:
        if not inst.mask_path.is_file():
            out.append(skip(inst, "missing_mask", f"{inst.mask_path}: not found"))
            continue
        try:
            mask = read_mask(inst.mask_path, shape=depth.shape)  # (H, W) bool
        except PoseregError as e:
            out.append(skip(inst, "bad_mask", str(e)))
            continue
        if not mask.any():
            out.append(skip(inst, "empty_mask", f"{inst.mask_path}: mask is empty"))
            continue
        rng = np.random.default_rng([seed, _TARGET_STREAM, job.scene_id, job.im_id, inst.gt_index])
        try:
            target = target_cloud(
                depth, mask, job.camera.K, inst.object_size, rng, params, where=str(inst.mask_path)
            )  # (N, 3)
        except PoseregError as e:
            out.append(skip(inst, "few_points", str(e)))
            continue
        out.append(_Kept(inst.gt_index, target))
    return out


def _scene_gt_info(files: SceneFiles, sid: int, required: bool) -> dict[int, list[GTInfo]] | None:
    info = files.gt_info(sid)
    if info is None and required:
        raise input_error(
            files.dataset.scene_dir(files.split, sid) / "scene_gt_info.json",
            "file not found (needed for the training skip rules px_count_valid / visib_fract)",
        )
    return info


def _wanted_targets(dataset: BopDataset, targets_only: bool) -> dict[tuple[int, int], set[int]] | None:
    """(scene, image) → obj_ids of test_targets_bop19.json, or None (take every GT instance)."""
    path = dataset.root / "test_targets_bop19.json"
    if not (targets_only and path.is_file()):
        return None
    wanted: dict[tuple[int, int], set[int]] = {}
    for t in io.read_targets(path):
        wanted.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    return wanted


@dataclass
class _Selection:
    """The instances to process, grouped by image, plus what was skipped before reading any image."""

    jobs: list[_ImageJob] = field(default_factory=list)
    gt: dict[tuple[int, int, int], GTPose] = field(default_factory=dict)  # (scene, image, gt index) → GT
    visib: dict[tuple[int, int, int], float] = field(default_factory=dict)  # -1 without scene_gt_info.json
    skipped: list[Failure] = field(default_factory=list)
    models: dict[int, ObjectModel] = field(default_factory=dict)  # read once (PLY parsing is slow)
    n_images: int = 0


def _select(
    ds: BopDataset,
    split: str,
    known: set[int],
    wanted: dict[tuple[int, int], set[int]] | None,
    train_filter: bool,
    images: set[tuple[int, int]] | None = None,
    files: SceneFiles | None = None,
) -> _Selection:
    """Walk the split's scenes; apply the target list, unknown-object and §5 rules (no image is read).

    ``images``: only these (scene, image) pairs (``max_images``); the others are not visited at all.
    """
    sel = _Selection()
    files = files or SceneFiles(ds, split)
    scene_ids = ds.scene_ids(split)
    if wanted is not None:
        for (s, im), objs in sorted(wanted.items()):
            if s not in scene_ids:
                d = f"scene {s} not in {ds.root / split}"
                sel.skipped += [Failure(s, im, o, -1, d, kind="image_missing") for o in sorted(objs)]
        scene_ids = sorted({s for s, _ in wanted} & set(scene_ids))
    if images is not None:
        scene_ids = [sid for sid in scene_ids if any(s == sid for s, _ in images)]
    for sid in scene_ids:
        scene_dir = ds.scene_dir(split, sid)
        scene_gt = files.gt(sid)
        cameras = files.camera(sid)
        gt_info = _scene_gt_info(files, sid, required=train_filter)
        im_ids = sorted(scene_gt) if wanted is None else sorted(im for s, im in wanted if s == sid)
        if images is not None:
            im_ids = [im for im in im_ids if (sid, im) in images]
        for im_id in im_ids:
            objs = None if wanted is None else wanted[(sid, im_id)]
            if im_id not in scene_gt:
                d = f"{scene_dir / 'scene_gt.json'}: no image {im_id}"
                sel.skipped += [Failure(sid, im_id, o, -1, d, kind="image_missing") for o in sorted(objs)]
                continue
            if im_id not in cameras:
                raise input_error(scene_dir / "scene_camera.json", f"no camera for image {im_id}")
            poses = scene_gt[im_id]
            infos = gt_info.get(im_id) if gt_info is not None else None
            if gt_info is not None and (infos is None or len(infos) != len(poses)):
                n_info = 0 if infos is None else len(infos)
                raise input_error(
                    scene_dir / "scene_gt_info.json",
                    f"image {im_id} has {n_info} entries, scene_gt.json has {len(poses)}",
                )
            if objs is not None:
                d = f"{scene_dir / 'scene_gt.json'}: image {im_id}"
                missing = sorted(objs - {p.obj_id for p in poses})
                sel.skipped += [Failure(sid, im_id, o, -1, d, kind="no_gt") for o in missing]
            instances = []
            for k, pose in enumerate(poses):
                if objs is not None and pose.obj_id not in objs:
                    continue
                reason, detail = None, ""
                if pose.obj_id not in known:
                    reason, detail = "unknown_obj_id", f"obj_id {pose.obj_id}"
                elif train_filter and infos[k].px_count_valid < MIN_PX_COUNT_VALID:
                    reason, detail = "px_count_valid", f"px_count_valid {infos[k].px_count_valid}"
                elif train_filter and infos[k].visib_fract < TRAIN_VISIB_MIN:
                    reason, detail = "visib_fract", f"visib_fract {infos[k].visib_fract:.3f}"
                if reason is not None:
                    sel.skipped.append(Failure(sid, im_id, pose.obj_id, k, detail, kind=reason))
                    continue
                if pose.obj_id not in sel.models:
                    sel.models[pose.obj_id] = ds.model(pose.obj_id)
                sel.gt[(sid, im_id, k)] = pose
                sel.visib[(sid, im_id, k)] = float(infos[k].visib_fract) if infos is not None else -1.0
                mask_path = ds.mask_path(split, sid, im_id, k)
                instances.append(_Instance(k, pose.obj_id, mask_path, sel.models[pose.obj_id].size))
            if instances:
                depth_path = ds.image_path(split, sid, im_id, "depth")
                sel.jobs.append(_ImageJob(sid, im_id, depth_path, cameras[im_id], tuple(instances)))
            sel.n_images += 1
    return sel


def _spread_images(
    files: SceneFiles, wanted: dict[tuple[int, int], set[int]] | None, max_images: int
) -> set[tuple[int, int]]:
    """``max_images`` (scene, image) pairs evenly spaced over the split in order (all when fewer)."""
    scene_ids = files.dataset.scene_ids(files.split)
    if wanted is not None:
        order = sorted(k for k in wanted if k[0] in set(scene_ids))
    else:
        order = [(sid, im) for sid in scene_ids for im in sorted(files.gt(sid))]
    if len(order) <= max_images:
        return set(order)
    idx = np.round(np.linspace(0, len(order) - 1, max_images)).astype(int)  # (max_images,), distinct
    return {order[i] for i in idx}


def _run(
    jobs: list[_ImageJob],
    params: CloudParams,
    seed: int,
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> list[list[_Kept | Failure]]:
    """Process every image, in ``workers`` processes (0: in this one); results in job order."""
    results: list[list[_Kept | Failure]] = [[] for _ in jobs]
    if workers >= 1 and len(jobs) > 1:
        # spawn, not fork: forking after Open3D/OpenMP threads have started can hang the children. (Scripts
        # calling this with workers ≥ 1 therefore need the usual `if __name__ == "__main__":` guard.)
        ctx = multiprocessing.get_context("spawn")
        ex = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx)
        try:
            futures = {ex.submit(_process_image, job, params, seed): i for i, job in enumerate(jobs)}
            for done, fut in enumerate(as_completed(futures), start=1):
                results[futures[fut]] = fut.result()
                if progress is not None:
                    progress(done, len(jobs))
        except BaseException:  # Ctrl-C or a worker error: drop the queued images instead of finishing them
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown()
    else:
        for i, job in enumerate(jobs):
            results[i] = _process_image(job, params, seed)
            if progress is not None:
                progress(i + 1, len(jobs))
    return results


def build_cache(
    dataset: BopDataset,
    split: str,
    *,
    params: CloudParams = CloudParams(),
    seed: int = 0,
    workers: int = 0,
    targets_only: bool | None = None,
    train_filter: bool | None = None,
    progress: Callable[[int, int], None] | None = None,
    max_images: int | None = None,
) -> tuple[PairCache, PrepareReport]:
    """Build the samples of ``split`` of ``dataset``; returns the cache (possibly empty) and the report.

    ``targets_only`` (default: ``split`` is the preset's test split) restricts the instances to the objects
    of ``test_targets_bop19.json`` when the file exists. ``train_filter`` (default: not the test split)
    applies the docs/DESIGN.md §5 skip rules. The mask is eroded when ``params.erode_mask`` or the preset
    says so (LM, LM-O). ``max_images`` takes that many images evenly spread over the split (e.g. a CPU-sized
    slice of LM's 50 000 PBR renders). ``progress(done, total)`` is called after each image. Bad dataset-level
    input (missing split, malformed JSON, a model that is no mesh) raises :class:`PoseregError`; bad
    instances are skipped and reported.
    """
    if seed < 0:
        raise PoseregError(f"seed must be >= 0, got {seed}")
    if workers < 0:
        raise PoseregError(f"workers must be >= 0, got {workers}")
    if max_images is not None and max_images < 1:
        raise PoseregError(f"max_images must be >= 1, got {max_images}")
    is_test = split == dataset.preset.test_split
    targets_only = is_test if targets_only is None else targets_only
    train_filter = (not is_test) if train_filter is None else train_filter
    ds = resolve_split(dataset, split)
    params = dataclasses.replace(params, erode_mask=params.erode_mask or ds.preset.erode_mask)
    known = set(dataset.obj_ids) & set(ds.obj_ids)  # LM-O on LM's renders: only LM-O's objects

    wanted = _wanted_targets(dataset, targets_only)
    files = SceneFiles(ds, split)  # each scene's files read once, by the spread and the selection
    images = None if max_images is None else _spread_images(files, wanted, max_images)
    sel = _select(ds, split, known, wanted, train_filter, images, files)
    report = PrepareReport(dataset=dataset.name, split=split, n_images=sel.n_images, skipped=sel.skipped)
    kept: list[tuple[tuple[int, int, int], np.ndarray]] = []  # ((scene, image, gt index), (N, 3))
    for job, res in zip(sel.jobs, _run(sel.jobs, params, seed, workers, progress), strict=True):
        for r in res:
            if isinstance(r, Failure):
                report.skipped.append(r)
            else:
                kept.append(((job.scene_id, job.im_id, r.gt_index), r.target))
    report.skipped.sort(key=lambda s: (s.scene_id, s.im_id, s.gt_index, s.obj_id))

    keys = [key for key, _ in kept]
    obj_ids = np.array([sel.gt[key].obj_id for key in keys], dtype=np.int64)  # (S,)
    report.kept_by_object = dict(sorted(Counter(obj_ids.tolist()).items()))
    pools = {}
    for o in report.kept_by_object:
        m = sel.models[o]
        pools[o] = source_pool(m.vertices, m.faces, np.random.default_rng([seed, _POOL_STREAM, o]), params)
    cache = PairCache(
        target=np.stack([tg for _, tg in kept]) if kept else np.zeros((0, params.n_target, 3), np.float32),
        R_gt=np.array([sel.gt[key].R for key in keys], dtype=np.float32).reshape(-1, 3, 3),  # (S, 3, 3)
        t_gt=np.array([sel.gt[key].t for key in keys], dtype=np.float32).reshape(-1, 3),  # (S, 3)
        obj_id=obj_ids,
        scene_id=np.array([key[0] for key in keys], dtype=np.int64),
        im_id=np.array([key[1] for key in keys], dtype=np.int64),
        gt_index=np.array([key[2] for key in keys], dtype=np.int64),
        diameter=np.array([ds.models_info[o]["diameter"] for o in obj_ids.tolist()], dtype=np.float32),
        visib_fract=np.array([sel.visib[key] for key in keys], dtype=np.float32),
        source_pools=pools,
        meta={
            "dataset": dataset.name,
            "split": split,
            "root": str(dataset.root),
            "split_root": str(ds.root),
            "params": dataclasses.asdict(params),
            "seed": seed,
            "targets_only": bool(targets_only),
            "train_filter": bool(train_filter),
            "max_images": max_images,
            "report": report.summary(),
        },
    )
    return cache, report


def save_report(path: str | Path, report: PrepareReport) -> None:
    """Write the report with every skipped instance as JSON (atomically), next to the cache."""
    write_json(
        path,
        {
            "dataset": report.dataset,
            "split": report.split,
            **report.summary(),
            "skipped_instances": [dataclasses.asdict(s) for s in report.skipped],
        },
    )
