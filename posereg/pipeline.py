"""The library API behind ``posereg register`` and ``posereg bop-export``.

:func:`estimate_pose` is one frame: depth + mask + K + model → target cloud → method → pose.
:func:`export_dataset` runs a method over the targets of a BOP split and writes the results CSV:
batched registration, clouds built by ``workers`` threads, whole images appended atomically (the
CSV is rewritten through a temp file + rename, never left truncated), resumable per target (a sidecar
JSON records what made the CSV, the targets done and each row's fingerprint), locked against a second
writer, and a bad instance becomes a reported failure with no row rather than a crash.
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.detections import DetectionIndex, detection_mask
from posereg.bop.results import format_row, parse_results, read_text, write_results
from posereg.bop.types import Estimate, ObjectModel, Target
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output, clean_stale_temps, file_lock, write_json
from posereg.geometry.clouds import CloudParams, target_cloud
from posereg.geometry.plausibility import implausible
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


# --- dataset export ----------------------------------------------------------------------------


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


@dataclass
class Failure:
    """An instance (or a whole image, gt_index = -1) that produced no row, and why."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_index: int
    reason: str
    detection: int = -1  # the detection's index in its file, when the instance came from one
    missing: str | None = None  # the input file that was missing: its target is retried on resume


@dataclass
class ExportReport:
    """What one export run did; ``stage_seconds`` holds per-instance seconds per stage."""

    out_csv: Path
    n_targets: int = 0  # target entries (scene, image, object) considered this run
    n_instances: int = 0  # GT instances attempted this run
    n_rows: int = 0  # rows written this run
    n_images: int = 0  # images processed this run
    n_images_skipped: int = 0  # images whose targets were all done before (resume)
    failures: list[Failure] = field(default_factory=list)
    stage_seconds: dict[str, list[float]] = field(default_factory=dict)
    colour: bool = False  # the images' colour was handed to the method (export_dataset's ``colour``)
    n_redone: int = 0  # targets recorded as done whose rows were gone from the CSV (resume): redone
    n_waiting: int = 0  # targets that failed for a missing input file: not done, retried on the next run

    def median_ms(self) -> dict[str, float]:
        """Median milliseconds per instance for each stage, plus 'total'."""
        return {k: 1000.0 * statistics.median(v) for k, v in self.stage_seconds.items() if v}


@dataclass
class _Prepared:
    """An image's instances with their target clouds, ready for registration."""

    scene_id: int
    im_id: int
    # (instance, target (N, 3) mm, cloud seconds, the view it was cut from)
    items: list[tuple[Instance, np.ndarray, float, View]]
    failures: list[Failure]
    n_targets: int
    targets: list[Target] = field(default_factory=list)


def instance_seed(seed: int, inst: Instance) -> np.random.Generator:
    """A generator per instance, so clouds do not depend on order, workers or resumption; by rank within
    its target, not by GT index, so a detection and the GT mask it equals give the same cloud."""
    return np.random.default_rng([seed, inst.scene_id, inst.im_id, inst.obj_id, inst.rank])


class _SceneFiles:
    """scene_camera / scene_gt per scene, read once (thread-safe enough: idempotent fills)."""

    def __init__(self, dataset: BopDataset, split: str):
        self.dataset, self.split = dataset, split
        self._camera: dict[int, dict] = {}
        self._gt: dict[int, dict] = {}
        self._gt_info: dict[int, dict | None] = {}

    def camera(self, scene_id: int):
        if scene_id not in self._camera:
            self._camera[scene_id] = self.dataset.scene_camera(self.split, scene_id)
        return self._camera[scene_id]

    def gt(self, scene_id: int):
        if scene_id not in self._gt:
            self._gt[scene_id] = self.dataset.scene_gt(self.split, scene_id)
        return self._gt[scene_id]

    def gt_info(self, scene_id: int):
        if scene_id not in self._gt_info:
            self._gt_info[scene_id] = self.dataset.scene_gt_info(self.split, scene_id)
        return self._gt_info[scene_id]


# BOP counts a GT instance in a target's inst_count when at least this fraction of it is visible.
MIN_VISIB_FRACT = 0.1


def pick_instances(gts: list, infos: list | None, obj_id: int, inst_count: int) -> list[int]:
    """The scene_gt indices to register for a target: ``inst_count`` instances of ``obj_id``, the most
    visible first when scene_gt_info.json is there (BOP's inst_count counts instances with
    visib_fract ≥ 0.1, so a hidden instance must not take a visible one's slot), in scene_gt order."""
    idx = [i for i, g in enumerate(gts) if g.obj_id == obj_id]
    if infos is not None and len(infos) == len(gts):
        idx.sort(key=lambda i: -infos[i].visib_fract)  # stable: ties keep scene_gt order
    return sorted(idx[: max(inst_count, 1)])


def _masks(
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
                lambda gi=gi: io.read_mask(dataset.mask_path(split, sid, im, gi), shape),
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


def _prepare_image(
    dataset: BopDataset,
    split: str,
    files: _SceneFiles,
    targets: list[Target],
    models: Callable[[int], ObjectModel],
    params: CloudParams,
    seed: int,
    detections: DetectionIndex | None = None,
    colour: bool = False,
    force: bool = False,
) -> _Prepared:
    """Load depth, masks and models of one image and build every instance's target cloud; with ``colour``
    also the image's rgb/ (or gray/) file, when it has one."""
    sid, im = targets[0].scene_id, targets[0].im_id
    prep = _Prepared(sid, im, [], [], len(targets), list(targets))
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
        rgb_path = dataset.colour_path(split, sid, im) if colour else None
        rgb = None if rgb_path is None else io.read_colour(rgb_path, depth.shape)  # (H, W, 3)
    except PoseregError as e:
        depth_path = dataset.image_path(split, sid, im, "depth")
        missing = None if depth_path.is_file() else str(depth_path)
        prep.failures += [Failure(sid, im, t.obj_id, -1, str(e), missing=missing) for t in targets]
        return prep
    for t in targets:
        instances, missing = _masks(dataset, split, t, gts[im], infos, detections, depth.shape)
        if missing is not None:
            prep.failures.append(missing)
        for inst, load_mask in instances:
            try:
                model = models(t.obj_id)
                mask = load_mask()  # (H, W) bool
                if not force and (bad := implausible(depth, mask, cam.K, model.diameter)) is not None:
                    raise PoseregError(f"{inst}: {bad[1]}")
                t0 = time.perf_counter()
                y = target_cloud(
                    depth, mask, cam.K, model.size, instance_seed(seed, inst), params, where=str(inst)
                )
                prep.items.append((inst, y, time.perf_counter() - t0, View(depth, mask, cam.K, rgb)))
            except PoseregError as e:
                mask_path = dataset.mask_path(split, sid, im, inst.gt_index) if inst.gt_index >= 0 else None
                missing = str(mask_path) if mask_path is not None and not mask_path.is_file() else None
                fail = Failure(sid, im, t.obj_id, inst.gt_index, str(e), inst.detection, missing)
                prep.failures.append(fail)
    return prep


def _register(
    method: RegistrationMethod,
    models: list[ObjectModel],
    clouds: list[np.ndarray],
    views: list[View],
    names: list[str],
) -> list[RegistrationResult | PoseregError]:
    """One batched call; if it fails on bad input, retry one by one so only the bad instance fails.

    Each result keeps its method's stage times, plus an equal share of whatever of the call's measured wall
    time those stages do not cover ('other': the batch's own bookkeeping), so an image's time is what the
    call cost, not only what its stages timed."""
    try:
        t0 = time.perf_counter()
        out: list = method.register_batch(models, clouds, None, views)
        wall = time.perf_counter() - t0
        covered = sum(sum(r.timings.values()) for r in out)
        rest = max(wall - covered, 0.0) / max(len(models), 1)
        for r in out:
            r.timings = {**r.timings, "other": rest} if r.timings else {"register": wall / max(len(out), 1)}
    except PoseregError:
        out = []
        for m, y, v, n in zip(models, clouds, views, names, strict=True):
            try:
                out.append(method.register(m, y, None, v))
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


def _chunks(images: Iterator[_Prepared], batch_size: int) -> Iterator[list[_Prepared]]:
    """Whole images grouped until they hold at least ``batch_size`` instances."""
    chunk: list[_Prepared] = []
    n = 0
    for p in images:
        chunk.append(p)
        n += len(p.items)
        if n >= batch_size:
            yield chunk
            chunk, n = [], 0
    if chunk:
        yield chunk


def group_by_image(targets: Iterable[Target]) -> dict[tuple[int, int], list[Target]]:
    """Targets grouped by (scene_id, im_id), in first-seen order."""
    out: dict[tuple[int, int], list[Target]] = {}
    for t in targets:
        out.setdefault((t.scene_id, t.im_id), []).append(t)
    return out


def sidecar_path(out_csv: str | Path) -> Path:
    """The JSON beside a results CSV recording what made it (BOP tools read only the CSV)."""
    out_csv = Path(out_csv)
    return out_csv.with_name(out_csv.name + ".json")


def lock_path(out_csv: str | Path) -> Path:
    out_csv = Path(out_csv)
    return out_csv.with_name(f".{out_csv.name}.lock")


def _run_identity(
    dataset: BopDataset,
    split: str,
    method: RegistrationMethod,
    params: CloudParams,
    seed: int,
    provenance: dict | None,
) -> dict:
    """What decides the rows: dataset, split, method and its options, seed, cloud parameters (JSON form)."""
    run = {
        "dataset": dataset.name,
        "split": split,
        "method": method.name,
        "seed": seed,
        "cloud": asdict(params),
        **(provenance or {}),
    }
    return json.loads(json.dumps(run, default=str))


Key = tuple[int, int, int]  # a target: (scene_id, im_id, obj_id)


def row_digest(line: str) -> str:
    """A results row's fingerprint, as the sidecar records it: its ids, score and pose as written (not its
    time, which grows when a resumed run adds a target to the image)."""
    return hashlib.sha256(",".join(line.strip().split(",")[:6]).encode()).hexdigest()[:16]


def _resume_state(out_csv: Path, run: dict) -> tuple[list[Estimate], set[Key], int]:
    """(rows kept, targets done, targets to redo) of an earlier run of the same ``run``; refuses a file made
    otherwise, or holding a row that run did not write (edited, or replaced by another run's CSV). A target
    recorded as done whose rows are gone from the CSV is redone."""
    text = read_text(out_csv)
    kept = parse_results(out_csv, text)
    side = sidecar_path(out_csv)
    if not side.is_file():
        if not kept:
            return [], set(), 0
        raise input_error(
            out_csv,
            f"holds results but no {side.name} saying what made them; pass --no-resume to overwrite it "
            "or pick another --out",
        )
    recorded = io.load_json(side)
    if not isinstance(recorded, dict) or not isinstance(recorded.get("run"), dict):
        raise input_error(side, "not a posereg results record (expected run and done)")
    if recorded["run"] != run:
        old = recorded["run"]
        diff = ", ".join(f"{k} {old.get(k)!r}" for k in sorted({*run, *old}) if run.get(k) != old.get(k))
        raise input_error(
            out_csv,
            f"was made by another run ({diff}); pass --no-resume to overwrite it or pick another --out",
        )
    try:
        done = {(int(s), int(i), int(o)) for s, i, o in recorded.get("done", [])}
        wrote = [((int(s), int(i), int(o)), str(d)) for s, i, o, d in recorded.get("rows", [])]
    except (TypeError, ValueError):
        raise input_error(side, "done / rows are not lists of [scene_id, im_id, obj_id(, digest)]") from None
    if "rows" not in recorded:  # a record from before rows were fingerprinted: its rows are its targets
        return kept, done | {(e.scene_id, e.im_id, e.obj_id) for e in kept}, 0
    lines = [(n, ln) for n, ln in enumerate(text.lstrip("\ufeff").splitlines(), start=1) if ln.strip()][1:]
    left = Counter(wrote)
    for e, (n, line) in zip(kept, lines, strict=True):
        key = ((e.scene_id, e.im_id, e.obj_id), row_digest(line))
        if left[key] <= 0:
            raise input_error(
                out_csv,
                f"row {n} (scene {e.scene_id} image {e.im_id} obj {e.obj_id}) is not one this run wrote "
                f"({side.name}): the CSV was edited or replaced since; pass --no-resume to redo it or pick "
                "another --out",
            )
        left[key] -= 1
    lost = {target for (target, _), n in left.items() if n > 0} & done
    done -= lost
    return [e for e in kept if (e.scene_id, e.im_id, e.obj_id) in done], done, len(lost)


def export_dataset(
    dataset: BopDataset,
    split: str,
    method: RegistrationMethod,
    out_csv: str | Path,
    *,
    all_instances: bool = False,
    targets_path: str | Path | None = None,
    workers: int = 1,
    batch_size: int = 16,
    resume: bool = True,
    params: CloudParams | None = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    on_result: Callable[[Instance, RegistrationResult], None] | None = None,
    provenance: dict | None = None,
    detections: str | Path | None = None,
    min_score: float | None = None,
    colour: bool = True,
    force: bool = False,
) -> ExportReport:
    """Register every target of ``split`` and write a BOP results CSV; see the module docstring.

    Targets: ``targets_path`` or ROOT/test_targets_bop19.json (``all_instances``: every GT instance); each
    registers up to inst_count GT instances of its object, each with its own mask_visib. An image's time is
    the sum of its instances' stage times. ``progress(done, total)`` after each image, ``on_result(instance,
    result)`` after each registration (benchmarks count matches against GT with it). RESULTS.csv.json beside
    the CSV records what made it (dataset, split, method, seed, cloud parameters, ``provenance``) and which
    targets are done: ``resume`` skips those and refuses another run's CSV; a lock fails a second writer at
    once. ``detections``: a BOP detections JSON whose masks stand for the GT masks (each detection of the
    object at or above ``min_score``, scored by :func:`combined_score`); a target with none is a failure.
    ``min_score`` also drops every estimate whose final score falls below it (a failure that says so).
    ``colour``: hand each image's rgb/ (or gray/) file to the method, when the split has one (recorded).
    An instance whose masked depth cannot show its model (:func:`~posereg.geometry.plausibility.implausible`)
    is a failure that says why, unless ``force`` (recorded).
    """
    out_csv = Path(out_csv)
    if workers < 1 or batch_size < 1:
        raise PoseregError(f"workers and batch size must be ≥ 1 (got {workers}, {batch_size})")
    check_output(out_csv, "results CSV")
    targets = dataset.all_targets(split) if all_instances else dataset.targets(split, targets_path)
    params = params or CloudParams(erode_mask=dataset.preset.erode_mask)
    index = DetectionIndex(detections, min_score) if detections is not None else None
    if min_score is not None and not 0.0 <= min_score <= 1.0:
        raise PoseregError(f"the minimum score must lie in [0, 1] (scores do), got {min_score}")
    if index is not None:
        check_detections(index, dataset, split)
    if index is not None:
        provenance = {**(provenance or {}), "detections": index.digest}
    if index is not None or min_score is not None:
        provenance = {**(provenance or {}), "min_score": min_score}
    colour = colour and uses_colour(method) and _has_colour(dataset, split)
    if colour:
        _check_colour(dataset, split, targets)
    provenance = {**(provenance or {}), "colour": colour, **({"force": True} if force else {})}
    run = _run_identity(dataset, split, method, params, seed, provenance)
    with file_lock(lock_path(out_csv), out_csv):
        for p in (out_csv, sidecar_path(out_csv)):
            clean_stale_temps(p)
        kept, done, redone = _resume_state(out_csv, run) if resume and out_csv.is_file() else ([], set(), 0)
        report = _export_locked(
            dataset,
            split,
            method,
            out_csv,
            targets,
            kept,
            done,
            run,
            workers,
            batch_size,
            params,
            seed,
            progress,
            on_result,
            index,
            colour,
            min_score,
            force,
        )
        report.n_redone = redone
        return report


def recorded_colour(out_csv: str | Path) -> bool | None:
    """Whether the run that wrote a results CSV matched colour, as its sidecar records; None if unknown (no
    sidecar: another tool's CSV, or one written before colour was recorded)."""
    side = sidecar_path(out_csv)
    try:
        run = json.loads(side.read_text()).get("run", {}) if side.is_file() else {}
    except (OSError, ValueError, AttributeError):
        return None
    value = run.get("colour") if isinstance(run, dict) else None
    return value if isinstance(value, bool) else None


def uses_colour(method: RegistrationMethod) -> bool:
    """Whether ``method`` reads a view's colour image: a verification (``+icp``) that weighs colour, or a
    method (an ``xyzrgb`` network) that reads colour itself."""
    config = getattr(method, "config", None)
    return float(getattr(config, "colour_weight", 0.0)) > 0.0 or bool(getattr(method, "reads_colour", False))


def _has_colour(dataset: BopDataset, split: str) -> bool:
    """Whether any scene of the split has an rgb/ or gray/ folder (then images are read with the depth)."""
    d = dataset.split_dir(split)
    return any((s / k).is_dir() for s in d.iterdir() if s.is_dir() for k in ("rgb", "gray"))


def _check_colour(dataset: BopDataset, split: str, targets: list[Target]) -> None:
    """The first target image's colour file is in its depth frame (same size), checked before any work: a
    split whose rgb/ is of another camera is one line, not a failure per image."""
    for t in targets[:1]:
        rgb_path = dataset.colour_path(split, t.scene_id, t.im_id)
        depth_path = dataset.image_path(split, t.scene_id, t.im_id, "depth")
        if rgb_path is not None and depth_path.is_file():
            io.read_colour(rgb_path, io.read_image(depth_path).shape[:2])


def check_detections(index: DetectionIndex, dataset: BopDataset, split: str) -> None:
    """Every detection names an image of the split and holds a decodable RLE of that image's size (checked
    before any work: a bad detections file is a one-line error, not a run of failures)."""
    files = _SceneFiles(dataset, split)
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


def _write_sidecar(out_csv: Path, run: dict, done: set[Key], rows: list[Estimate]) -> None:
    """The record: what made the CSV, the targets done, and each row's fingerprint (:func:`row_digest`), so
    a resume finds rows deleted from the CSV, or rows it did not write."""
    prints = [[e.scene_id, e.im_id, e.obj_id, row_digest(format_row(e))] for e in rows]
    write_json(sidecar_path(out_csv), {"run": run, "done": sorted(done), "rows": prints}, indent=1)


def _export_locked(
    dataset: BopDataset,
    split: str,
    method: RegistrationMethod,
    out_csv: Path,
    targets: list[Target],
    kept: list[Estimate],
    done: set[tuple[int, int, int]],
    run: dict,
    workers: int,
    batch_size: int,
    params: CloudParams,
    seed: int,
    progress: Callable[[int, int], None] | None,
    on_result: Callable[[Instance, RegistrationResult], None] | None,
    detections: DetectionIndex | None = None,
    colour: bool = False,
    min_score: float | None = None,
    force: bool = False,
) -> ExportReport:
    """:func:`export_dataset` once the lock is held and the earlier run's rows are known."""
    by_image = {
        k: [t for t in ts if (t.scene_id, t.im_id, t.obj_id) not in done]
        for k, ts in group_by_image(targets).items()
    }
    todo = [k for k, ts in by_image.items() if ts]
    report = ExportReport(out_csv, n_images_skipped=len(by_image) - len(todo), colour=colour)
    earlier = {(e.scene_id, e.im_id) for e in kept}  # images with rows already: their time adds up
    files = _SceneFiles(dataset, split)
    model_cache: dict[int, ObjectModel] = {}

    def model(obj_id: int) -> ObjectModel:
        if obj_id not in model_cache:
            model_cache[obj_id] = dataset.model(obj_id)
        return model_cache[obj_id]

    # every model first: a mesh in the wrong units stops the run here, with its file, not per instance
    wanted = {t.obj_id for k in todo for t in by_image[k]}
    known = set(dataset.obj_ids) if wanted else set()
    for obj_id in sorted(wanted & known):
        model(obj_id)

    def prepare(key: tuple[int, int]) -> _Prepared:
        ts = by_image[key]
        return _prepare_image(dataset, split, files, ts, model, params, seed, detections, colour, force)

    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    prepared = pool.map(prepare, todo) if pool else map(prepare, todo)
    n_done = 0
    try:
        for chunk in _chunks(iter(prepared), batch_size):
            prior = set(done)  # what the record may say is done until this chunk's rows are in the CSV
            items = [it for p in chunk for it in p.items]
            results = _register(
                method,
                [model(i.obj_id) for i, *_ in items],
                [y for _, y, *_ in items],
                [v for *_, v in items],
                [str(i) for i, *_ in items],
            )
            by_inst = {it[0]: (it, r) for it, r in zip(items, results, strict=True)}
            new_rows: list[Estimate] = []
            for p in chunk:
                report.n_targets += p.n_targets
                report.n_instances += len(p.items) + sum(
                    f.gt_index >= 0 or f.detection >= 0 for f in p.failures
                )
                report.failures += p.failures
                rows, image_s = [], 0.0
                for inst, _, cloud_s, _ in p.items:
                    _, r = by_inst[inst]
                    if isinstance(r, PoseregError):
                        report.failures.append(
                            Failure(inst.scene_id, inst.im_id, inst.obj_id, inst.gt_index, str(r))
                        )
                        continue
                    stages = {"cloud": cloud_s, **r.timings}
                    for k, v in {**stages, "total": sum(stages.values())}.items():
                        report.stage_seconds.setdefault(k, []).append(v)
                    image_s += sum(stages.values())
                    score = float(r.score)
                    if detections is not None:
                        score = combined_score(detections.score(inst.detection), score)
                    if min_score is not None and score < min_score:  # dropped, and said so
                        why = f"{inst}: score {score:.4f} is below the minimum score {min_score:g}"
                        ids = (inst.scene_id, inst.im_id, inst.obj_id, inst.gt_index)
                        report.failures.append(Failure(*ids, why, inst.detection))
                        continue
                    rows.append(Estimate(p.scene_id, p.im_id, inst.obj_id, score, r.R, r.t))
                    if on_result:
                        on_result(inst, r)
                if rows and (p.scene_id, p.im_id) in earlier:  # BOP: one time per image, all its rows
                    same = [e for e in kept if (e.scene_id, e.im_id) == (p.scene_id, p.im_id)]
                    image_s += same[0].time
                    for e in same:
                        e.time = image_s
                for e in rows:
                    e.time = image_s
                new_rows += rows
                report.n_images += 1
                waiting = {(f.scene_id, f.im_id, f.obj_id) for f in p.failures if f.missing is not None}
                report.n_waiting += len(waiting)
                done.update(k for t in p.targets if (k := (t.scene_id, t.im_id, t.obj_id)) not in waiting)
            kept += new_rows
            report.n_rows += len(new_rows)
            _write_sidecar(out_csv, run, prior, kept)  # the new rows' fingerprints before the rows
            write_results(out_csv, kept)  # whole images, atomically
            _write_sidecar(out_csv, run, done, kept)  # after the rows: a target marked done has its rows
            for _ in chunk:
                n_done += 1
                if progress:
                    progress(n_done, len(todo))
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    if not out_csv.is_file() or not sidecar_path(out_csv).is_file():
        write_results(out_csv, kept)  # nothing to do: still leave a valid (header-only) CSV
        _write_sidecar(out_csv, run, done, kept)
    return report
