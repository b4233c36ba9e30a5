"""Every instance of one frame in one call: masks and objects in, one batched registration, a pose each out.

Masks come from mask files, a detections JSON (the image's detections) or an instance-label image; objects
from one mesh or a BOP models folder. :func:`register_frame` draws each instance's target cloud with the
generator a single ``register`` call would use and hands them all to one ``register_batch`` call, so the
poses are those of one call per instance (a learned method runs its network on several pairs per pass).
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.images import read_image, read_mask
from posereg.bop.models import model_units_warning, read_model, resolve_mesh_units
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError, input_error
from posereg.geometry.clouds import CloudParams, target_cloud
from posereg.geometry.plausibility import implausible
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.pipeline import combined_score, register_many, uses_colour

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb")


@dataclass(frozen=True)
class MaskSpec:
    """One instance's mask before its model is known: where it came from (as messages name it), the object
    it is of when the source says (a detection's category, a label's map entry, FILE:OBJ_ID), its score."""

    source: str
    mask: np.ndarray  # (H, W) bool
    obj_id: int | None = None
    detection_score: float | None = None


@dataclass(frozen=True)
class FrameInstance:
    """One instance to register: its mask, its model (mm), where the mask came from, the object's id."""

    mask: np.ndarray  # (H, W) bool
    model: ObjectModel
    source: str
    obj_id: int | None = None
    detection_score: float | None = None  # the detector's confidence: the score is it times the fit's
    init: np.ndarray | None = None  # (4, 4) model→camera start, mm


@dataclass
class InstanceResult:
    """An instance's outcome: the pose, or why there is none (``refused``: the plausibility check said so;
    ``force`` registers such an instance, its reason then a ``warning``)."""

    instance: FrameInstance
    result: RegistrationResult | None = None
    error: str | None = None
    refused: bool = False
    warning: str | None = None
    colour: bool = False  # the view's colour image was handed to the method
    timings: dict[str, float] = field(default_factory=dict)


def split_id(value: str, what: str) -> tuple[Path, int | None]:
    """``FILE[:N]`` → (FILE, N or None); a name that is itself a file keeps its colon."""
    path, sep, n = value.rpartition(":")
    if not sep or Path(value).is_file():
        return Path(value), None
    if not n.isdigit():
        raise input_error(what, f"{value!r}: expected FILE or FILE:OBJ_ID")
    return Path(path), int(n)


def masks_from_files(values: Sequence[str], shape: tuple[int, int]) -> list[MaskSpec]:
    """``--mask FILE[:OBJ_ID]`` each → a MaskSpec (an empty mask is refused, naming its file)."""
    out = []
    for value in values:
        path, obj = split_id(value, "--mask")
        mask = read_mask(path, shape)  # (H, W) bool
        if not mask.any():
            raise input_error(path, "mask is empty")
        out.append(MaskSpec(str(path), mask, obj))
    return out


def masks_from_labels(
    path: Path, shape: tuple[int, int], label_map: Path | None = None, labels_are_ids: bool = False
) -> list[MaskSpec]:
    """An instance-label image (8 or 16 bit, one channel, 0 = background) → one MaskSpec per non-zero value,
    ascending. Its object: ``label_map``'s entry ({"label": obj_id} JSON; a value it lacks is refused), else
    the value itself when ``labels_are_ids`` (a models folder with no map), else unknown."""
    img = read_image(path)
    if img.ndim != 2 or img.dtype.kind != "u":
        raise input_error(
            path, f"a label image must be one channel of 8 or 16 bits, got {img.dtype} {img.shape}"
        )
    if img.shape != tuple(shape):
        raise input_error(path, f"labels are {img.shape[1]}x{img.shape[0]}, depth is {shape[1]}x{shape[0]}")
    values = [int(v) for v in np.unique(img) if v != 0]
    if not values:
        raise input_error(path, "holds no label (every pixel is 0)")
    ids = read_label_map(label_map) if label_map is not None else None
    out = []
    for v in values:
        if ids is not None and v not in ids:
            raise input_error(label_map, f"has no entry for label {v} of {path}")
        obj = ids[v] if ids is not None else (v if labels_are_ids else None)
        out.append(MaskSpec(f"{path}: label {v}", img == v, obj))
    return out


def read_label_map(path: Path) -> dict[int, int]:
    """A label map JSON ``{"label value": obj_id, …}`` → {value: obj_id}."""
    raw = io.load_json(path)
    if not isinstance(raw, dict) or not raw:
        raise input_error(path, 'expected a JSON object {"label value": obj_id, ...}')
    out = {}
    for k, v in raw.items():
        if not (str(k).isdigit() and isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            raise input_error(path, f"entry {k!r}: {v!r} is not a label value mapped to an obj_id (integers)")
        out[int(k)] = v
    return out


def masks_from_detections(
    path: Path,
    shape: tuple[int, int],
    image: tuple[int | None, int | None] = (None, None),
    min_score: float | None = None,
) -> tuple[list[MaskSpec], tuple[int, int]]:
    """The detections of one image in a BOP detections JSON, in file order, at or above ``min_score`` →
    (MaskSpecs, (scene_id, im_id)). ``image`` (scene_id, im_id), either None for any, picks the image; a
    file holding several images needs it."""
    from posereg.bop.detections import detection_mask, read_detections

    scene, im = image
    found = [
        (k, d)
        for k, d in enumerate(read_detections(path))
        if (scene is None or d.scene_id == scene) and (im is None or d.im_id == im)
    ]
    images = sorted({(d.scene_id, d.im_id) for _, d in found})
    if not images:
        which = "" if image == (None, None) else f" of scene {scene} image {im}"
        raise input_error(path, f"holds no detection{which}")
    if len(images) > 1:
        raise input_error(
            path, f"holds detections of {len(images)} images: choose one with --scene-id and --im-id"
        )
    out = []
    for k, d in found:
        if min_score is not None and d.score < min_score:
            continue
        try:
            mask = detection_mask(d, shape, f"detection {k}")
        except PoseregError as e:
            raise input_error(path, str(e)) from None
        out.append(MaskSpec(f"{path}: detection {k}", mask, d.obj_id, d.score))
    if not out:
        raise input_error(path, f"holds no detection at or above --min-score {min_score:g}")
    return out, images[0]


def models_folder(path: Path) -> Path:
    """A BOP models folder (its models_info.json), or a BOP root's models/ folder."""
    for d in (path, path / "models"):
        if (d / "models_info.json").is_file():
            return d
    raise input_error(path, "not a BOP models folder (no models_info.json there, nor in models/)")


def model_id(path: Path) -> int | None:
    """The obj_id a mesh's name carries (obj_000005.ply → 5), or None."""
    m = re.fullmatch(r"obj_(\d+)", path.stem)
    return int(m[1]) if m else None


def assign_models(
    specs: list[MaskSpec], files: Sequence[Path], folder: Path | None
) -> list[tuple[MaskSpec, Path, int | None]]:
    """Each mask's (spec, mesh file, obj_id). One file: every instance's (a spec of another object than the
    file's obj_NNNNNN is refused); one file per mask: paired in order; ``folder``: obj_NNNNNN.ply by the
    spec's object, which models_info.json must list."""
    if folder is not None:
        folder = models_folder(folder)
        known = io.read_models_info(folder / "models_info.json")
        out = []
        for s in specs:
            if s.obj_id is None:
                raise input_error(
                    s.source.split(": ")[0], "names no object: give FILE:OBJ_ID, or --label-map"
                )
            if s.obj_id not in known:
                raise input_error(folder / "models_info.json", f"has no object {s.obj_id} ({s.source})")
            out.append((s, folder / f"obj_{s.obj_id:06d}.ply", s.obj_id))
        return out
    if len(files) not in (1, len(specs)):
        raise PoseregError(f"{len(files)} models for {len(specs)} masks: give one model, or one per --mask")
    paired = files if len(files) == len(specs) else [files[0]] * len(specs)
    out = []
    for s, f in zip(specs, paired, strict=True):
        named = model_id(f)
        if s.obj_id is not None and named is not None and s.obj_id != named:
            raise input_error(
                s.source.split(": ")[0], f"{s.source} is of object {s.obj_id}, {f.name} is {named}"
            )
        out.append((s, f, named if named is not None else s.obj_id))
    return out


@dataclass(frozen=True)
class LoadedModel:
    """A mesh read for registration: the model (mm), its units and why, a metres warning (--mesh-units mm)."""

    model: ObjectModel
    units: str
    units_from: str
    metres: str | None


def load_model(
    path: Path, mesh_units: str, depth_mm: np.ndarray, K: np.ndarray, masks: Sequence[np.ndarray]
) -> LoadedModel:
    """Read a mesh as ``register`` does (obj_id 0, its own diameter) and resolve its units: auto reads the
    models_info.json beside it, else its size, else the unit some instance's masked depth fits."""
    obj = read_model(path, 0)
    metres = model_units_warning(obj) if mesh_units == "mm" else None

    def fits(diameter_mm: float) -> bool:
        return any(implausible(depth_mm, m, K, diameter_mm) is None for m in masks)

    obj, used, how = resolve_mesh_units(obj, mesh_units, fits)
    return LoadedModel(obj, used, how, metres)


def register_frame(
    depth_mm: np.ndarray,
    K: np.ndarray,
    instances: Sequence[FrameInstance],
    method: RegistrationMethod,
    params: CloudParams = CloudParams(),
    *,
    seed: int = 0,
    rgb: np.ndarray | None = None,
    force: bool = False,
    depth_name: str = "depth",
) -> list[InstanceResult]:
    """Register every instance of one frame (depth_mm (H, W) mm, K (3, 3), rgb (H, W, 3) or None) in one
    ``register_batch`` call; each target cloud from ``default_rng(seed)``, as one estimate_pose call draws it.
    An instance that fails (too little depth, implausible unless ``force``) has an error, not a pose; the
    others keep theirs. A detected mask's score is the detector's times the fit's. Timings: 'cloud' plus the
    method's stages (a batched network's time shared out)."""
    out = [InstanceResult(inst) for inst in instances]
    todo: list[tuple[InstanceResult, np.ndarray, View]] = []
    for r in out:
        inst = r.instance
        if inst.mask.shape != depth_mm.shape:
            (h, w), (H, W) = inst.mask.shape[:2], depth_mm.shape[:2]
            r.error = f"{inst.source}: mask is {w}x{h}, depth is {W}x{H}"
            continue
        if (bad := implausible(depth_mm, inst.mask, K, inst.model.diameter)) is not None:
            culprit = f"{depth_name} with {inst.source}" if bad[0] == "mask" else depth_name
            if not force:
                r.error, r.refused = f"{culprit}: {bad[1]}", True
                continue
            r.warning = f"{culprit}: {bad[1]}"
        t0 = time.perf_counter()
        try:
            y = target_cloud(
                depth_mm, inst.mask, K, inst.model.size, np.random.default_rng(seed), params, inst.source
            )  # (N, 3) mm
        except PoseregError as e:
            r.error = str(e)
            continue
        r.timings = {"cloud": time.perf_counter() - t0}
        r.colour = rgb is not None and inst.model.colour is not None and uses_colour(method, inst.model)
        todo.append((r, y, View(depth_mm, inst.mask, K, rgb if r.colour else None)))
    _register_all(method, todo)
    return out


def _register_all(method: RegistrationMethod, todo: list[tuple[InstanceResult, np.ndarray, View]]) -> None:
    """One batched call over ``todo`` (:func:`~posereg.pipeline.register_many`: on bad input one call each,
    so that only the bad instance fails); a detection's estimate is scored detection × fit."""
    if not todo:
        return
    results = register_many(
        method,
        [r.instance.model for r, _, _ in todo],
        [y for _, y, _ in todo],
        [v for *_, v in todo],
        [r.instance.source for r, _, _ in todo],
        [r.instance.init for r, _, _ in todo],
    )
    for (r, _, _), res in zip(todo, results, strict=True):
        if isinstance(res, PoseregError):
            r.error = str(res)
            continue
        res.timings = {**r.timings, **res.timings}
        if r.instance.detection_score is not None:
            res.score = combined_score(r.instance.detection_score, res.score)
        r.result = res


def frame_time(results: Sequence[InstanceResult]) -> float:
    """The frame's seconds, as BOP's time column: every registered instance's stage times summed."""
    return math.fsum(sum(r.result.timings.values()) for r in results if r.result is not None)


def instances_of(
    assigned: Sequence[tuple[MaskSpec, Path, int | None]],
    load: Callable[[Path, Sequence[np.ndarray]], LoadedModel],
) -> tuple[list[FrameInstance], dict[Path, LoadedModel]]:
    """The FrameInstances of assigned masks, each mesh loaded once by ``load(path, its masks)``."""
    loaded: dict[Path, LoadedModel] = {}
    for path in dict.fromkeys(p for _, p, _ in assigned):
        loaded[path] = load(path, [s.mask for s, p, _ in assigned if p == path])
    instances = [
        FrameInstance(s.mask, loaded[p].model, s.source, obj, s.detection_score) for s, p, obj in assigned
    ]
    return instances, loaded
