"""A BOP dataset on disk: presets per dataset name and path helpers for any root and split."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TypeVar

import numpy as np

from posereg.bop import io
from posereg.bop.images import read_depth
from posereg.bop.models import read_model
from posereg.bop.targets import TARGETS_FILES, TASKS, file_task, read_image_targets, targets_task
from posereg.bop.types import Camera, GTInfo, GTPose, ImageTarget, ObjectModel, Target
from posereg.errors import PoseregError, input_error

_T = TypeVar("_T", Target, ImageTarget)


@dataclass(frozen=True)
class DatasetPreset:
    """What differs between BOP datasets: split names, model set, camera, mask handling, and the BOP
    toolkit's parameters (bop_toolkit_lib/dataset_params.py, scripts/eval_bop19_pose.py) used here."""

    name: str
    test_split: str
    train_splits: tuple[str, ...]
    train_dataset: str | None = None  # LM-O trains on LM's renders
    erode_mask: bool = False  # LM: erode the mask (2×2 kernel, 2 iterations) before back-projection
    K: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy (documentation / defaults)
    image_size: tuple[int, int] = (640, 480)  # width, height (of the evaluation sensor)
    sensor: str | None = None  # BOP24 sets: the evaluation sensor, whose files end in _<sensor>
    depth_range: tuple[float, float] | None = None  # mm, camera–object distances of the test split
    vsd_delta: float | None = None  # mm, VSD's δ (None: the toolkit scores no VSD there; 15 mm is used)
    modalities: tuple[str, ...] = ("rgb", "depth")  # the evaluation sensor's images
    eval_modality: str | None = None  # the toolkit's evaluation modality (None: implicit, classic sets)
    extra: dict = field(default_factory=dict)


_LM_K = (572.4114, 573.57043, 325.2611, 242.04899)
_GREY = ("gray", "depth")

# The toolkit's figures (bop_toolkit_lib/dataset_params.py, test split; T-LESS and HB: their default,
# Primesense images; scripts/eval_bop19_pose.py: δ), docs/EXPERIMENTS.md session 20:
# name: (test split, train splits, image size (w, h), depth range mm or None, VSD δ mm or None)
_TOOLKIT: dict[str, tuple] = {
    "lm": ("test", ("train_pbr",), (640, 480), (600.90, 1102.35), 15.0),
    "lmo": ("test", ("train_pbr",), (640, 480), (346.31, 1499.84), 15.0),
    "tless": ("test_primesense", ("train_pbr", "train_primesense", "train_render_reconst"), (720, 540),
              (649.89, 940.04), 15.0),
    "tudl": ("test", ("train_real", "train_render", "train_pbr"), (640, 480), (569.88, 1995.27), 15.0),
    "icbin": ("test", ("train_pbr", "train"), (640, 480), (454.56, 1076.29), 15.0),
    "itodd": ("test", ("train_pbr",), (1280, 960), (638.38, 775.97), 5.0),
    "hb": ("test_primesense", ("train_pbr",), (640, 480), (438.24, 1416.97), 15.0),
    "ycbv": ("test", ("train_real", "train_pbr", "train_synt"), (640, 480), (612.92, 1243.59), 15.0),
    # BOP-H3 (HOT3D has no depth: NO_DEPTH) and BOP-Industrial, scored by 6D detection: no VSD
    "hopev2": ("test", ("train_pbr",), (1920, 1080), None, None),
    "handal": ("test", ("train_pbr",), (1920, 1440), None, None),
    "ipd": ("test", ("train_pbr",), (2064, 1544), None, None),
    "xyzibd": ("test", ("train_pbr",), (1440, 1080), None, None),
    "itoddmv": ("test", ("train_pbr",), (1280, 960), (638.38, 775.97), None),
}  # fmt: skip
# What else differs: posereg's own (LM's mask erosion, the cameras' K) and the evaluation sensors' images
_OWN: dict[str, dict] = {
    "lm": {"erode_mask": True, "K": _LM_K},
    "lmo": {"erode_mask": True, "K": _LM_K, "train_dataset": "lm"},
    "tudl": {"K": (515.0, 515.0, 321.566, 214.08)},
    "ycbv": {"K": (1066.778, 1067.487, 312.987, 241.311)},
    "itodd": {"modalities": _GREY},
    "ipd": {"sensor": "photoneo", "eval_modality": "rgb"},
    "xyzibd": {"sensor": "xyz", "modalities": _GREY, "eval_modality": "gray"},
    "itoddmv": {"sensor": "3dlong", "modalities": _GREY, "eval_modality": "gray"},
}

PRESETS: dict[str, DatasetPreset] = {
    name: DatasetPreset(
        name, test, train, image_size=size, depth_range=depth, vsd_delta=delta, **_OWN.get(name, {})
    )
    for name, (test, train, size, depth, delta) in _TOOLKIT.items()
}
PRESETS["synth"] = DatasetPreset("synth", "test", ("train",), vsd_delta=15.0)

# BOP datasets without depth images, refused by name or by their split folders (HOT3D: Aria / Quest 3)
NO_DEPTH: dict[str, tuple[str, ...]] = {
    "hot3d": ("test_aria", "test_quest3", "train_aria", "train_quest3"),
}


def refuse_no_depth(name: str, root: Path | None = None) -> None:
    """One line refusing a dataset without depth, named ``name`` or (``root``) laid out as one."""
    for bad, splits in NO_DEPTH.items():
        hit = name.lower() == bad or (root is not None and any((root / s).is_dir() for s in splits))
        if hit:
            what = f"{bad.upper()} has no depth images, and posereg registers depth: it cannot use it"
            if root is not None:
                raise input_error(root, what)
            raise PoseregError(f"dataset {name}: {what}")


# How far a scene camera's focal length may be from its preset's: YCB-V's two cameras differ by 1 %, the
# presets' cameras by 11 % (TUD-L against LM) and more
PRESET_FOCAL_TOL = 0.05


def get_preset(name: str) -> DatasetPreset:
    """Preset by dataset name (unknown names get a generic BOP preset with a 'test' split; a dataset
    without depth, :data:`NO_DEPTH`, is refused)."""
    refuse_no_depth(name)
    return PRESETS.get(name, DatasetPreset(name, "test", ("train",)))


class BopDataset:
    """A BOP dataset root (``ROOT/models``, ``ROOT/SPLIT/SCENE/...``). Lengths in mm."""

    def __init__(
        self,
        root: str | Path,
        name: str | None = None,
        models_info: str | Path | None = None,
        sensor: str | None = None,
    ):
        """models_info: another models_info.json to use for every model (e.g. with the symmetries that
        ``posereg symmetries`` found), instead of the dataset's own (models/ and models_eval/).
        sensor: read a BOP24 per-sensor layout (scene_camera_<sensor>.json, depth_<sensor>/, ...); None:
        the preset's evaluation sensor, "" the classic names."""
        self.root = Path(root)
        if not self.root.is_dir():
            raise input_error(self.root, "dataset root not found")
        self.name = name or self.root.name
        refuse_no_depth(self.name, self.root)
        self.name_guessed = name is None  # the preset follows the folder's name: check it against the data
        self.preset = get_preset(self.name)
        self.models_info_path = Path(models_info) if models_info is not None else None
        self.sensor = (self.preset.sensor if sensor is None else sensor) or None

    def file_name(self, base: str) -> str:
        """A scene file or folder's name in this layout: with a sensor, ``scene_camera.json`` →
        ``scene_camera_<sensor>.json`` and ``depth`` → ``depth_<sensor>``; without, unchanged."""
        return io.sensor_name(base, self.sensor)

    def preset_note(self, split: str | None = None) -> str:
        """Which preset is used and why, as one line. A preset guessed from the folder's name is refused
        when the split's first scene camera contradicts it (a focal length off the preset's)."""
        p = self.preset
        why = f"from the folder name {self.root}" if self.name_guessed else "--dataset"
        masks = "eroded" if p.erode_mask else "not eroded"
        if p.name not in PRESETS:
            return (
                f"dataset {self.name} ({why}): no preset of that name, generic BOP settings (masks {masks})"
            )
        if self.name_guessed and p.K is not None:
            self._check_camera(self.root / (split or p.test_split))
        return f"dataset {self.name} ({why}): its preset (test split {p.test_split!r}, masks {masks})"

    def _check_camera(self, split_dir: Path) -> None:
        name = self.file_name("scene_camera.json")
        scenes = sorted(d for d in split_dir.glob("*") if (d / name).is_file())
        if not scenes:
            return  # no camera to tell (a missing split fails later, with its own message)
        path = scenes[0] / name
        cams = io.read_scene_camera(path, depth_scale=1.0)  # only K is looked at
        if not cams:
            return
        K, (pfx, pfy) = next(iter(cams.values())).K, self.preset.K[:2]
        fx, fy = float(K[0, 0]), float(K[1, 1])
        if max(abs(fx / pfx - 1.0), abs(fy / pfy - 1.0)) > PRESET_FOCAL_TOL:
            raise input_error(
                path,
                f"focal length fx={fx:.1f}, fy={fy:.1f} does not match the {self.name} preset's ({pfx:g}, "
                f"{pfy:g}) that the folder name {self.root.name!r} chose: name the dataset with --dataset",
            )

    # --- models -----------------------------------------------------------------------------
    def models_dir(self, eval: bool = False) -> Path:
        d = self.root / ("models_eval" if eval else "models")
        if eval and not d.is_dir():
            d = self.root / "models"  # fall back: models_eval is optional for our own datasets
        return d

    @cached_property
    def models_info(self) -> dict[int, dict]:
        p = self.models_info_path or self.models_dir() / "models_info.json"
        if not p.is_file():
            raise input_error(p, "models_info.json not found")
        return io.read_models_info(p)

    def model(self, obj_id: int, eval: bool = False) -> ObjectModel:
        """The model of ``obj_id`` (``eval=True``: models_eval/, used by the error functions)."""
        obj_id = int(obj_id)
        if obj_id not in self.models_info:
            raise input_error(self.models_dir() / "models_info.json", f"unknown obj_id {obj_id}")
        d = self.models_dir(eval)
        info = self.models_info
        if eval and self.models_info_path is None and (d / "models_info.json").is_file():
            info = io.read_models_info(d / "models_info.json")
        return read_model(d / f"obj_{obj_id:06d}.ply", obj_id, info.get(obj_id, self.models_info[obj_id]))

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    # --- splits and scenes ------------------------------------------------------------------
    def split_dir(self, split: str) -> Path:
        d = self.root / split
        if not d.is_dir():
            raise input_error(d, f"split '{split}' not found in {self.root}")
        return d

    def scene_ids(self, split: str) -> list[int]:
        d = self.split_dir(split)
        return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, split: str, scene_id: int) -> Path:
        return self.split_dir(split) / f"{scene_id:06d}"

    def scene_camera(self, split: str, scene_id: int) -> dict[int, Camera]:
        return io.read_scene_camera(self.scene_dir(split, scene_id) / self.file_name("scene_camera.json"))

    def scene_gt(self, split: str, scene_id: int) -> dict[int, list[GTPose]]:
        return io.read_scene_gt(self.scene_dir(split, scene_id) / self.file_name("scene_gt.json"))

    def scene_gt_info(self, split: str, scene_id: int) -> dict[int, list[GTInfo]] | None:
        p = self.scene_dir(split, scene_id) / self.file_name("scene_gt_info.json")
        return io.read_scene_gt_info(p) if p.is_file() else None

    def image_path(self, split: str, scene_id: int, im_id: int, kind: str) -> Path:
        """``kind`` ∈ {depth, rgb, gray} (its folder ends in _<sensor> with a sensor); BOP uses .png (rgb
        may be .jpg; ITODD and ITODD-MV store .tif)."""
        base = self.scene_dir(split, scene_id) / self.file_name(kind) / f"{im_id:06d}"
        for ext in (".png", ".jpg", ".tif", ".tiff"):
            if base.with_suffix(ext).is_file():
                return base.with_suffix(ext)
        return base.with_suffix(".png")

    def colour_path(self, split: str, scene_id: int, im_id: int) -> Path | None:
        """The image's rgb/ (else gray/) file, or None when the split has neither for it."""
        for kind in ("rgb", "gray"):
            p = self.image_path(split, scene_id, im_id, kind)
            if p.is_file():
                return p
        return None

    def mask_path(self, split: str, scene_id: int, im_id: int, gt_index: int, visib: bool = True) -> Path:
        kind = "mask_visib" if visib else "mask"
        return self.scene_dir(split, scene_id) / self.file_name(kind) / f"{im_id:06d}_{gt_index:06d}.png"

    def depth(self, split: str, scene_id: int, im_id: int, camera: Camera) -> np.ndarray:
        return read_depth(self.image_path(split, scene_id, im_id, "depth"), camera.depth_scale)

    def has_depth(self, split: str) -> bool:
        d = self.split_dir(split)
        return any((s / self.file_name("depth")).is_dir() for s in d.iterdir() if s.is_dir())

    def targets(
        self, split: str | None = None, path: str | Path | None = None, visib_min: float | None = None
    ) -> list[Target]:
        """Targets from ``path`` or ROOT/test_targets_bop19.json; for other splits, every GT instance
        (``visib_min``: those at least that visible, as the toolkit's enumerate_test_targets.py lists)."""
        split = split or self.preset.test_split
        if path is None:
            p = self.root / "test_targets_bop19.json"
            if split == self.preset.test_split and p.is_file():  # scenes not downloaded are left out
                listed = [t for t in io.read_targets(p) if (self.root / split / f"{t.scene_id:06d}").is_dir()]
                return self._listed_images(split, listed, p)
            return self.all_targets(split, visib_min)
        return self._listed_images(split, io.read_targets(path), Path(path))

    def image_targets(self, split: str | None = None, path: str | Path | None = None) -> list[ImageTarget]:
        """6D detection targets: the images of ``path``, else of ROOT/test_targets_bop24.json (then
        test_targets_bop19.json) for the test split, scenes not downloaded left out; else every image
        with GT."""
        split = split or self.preset.test_split
        if path is not None:
            return self._listed_images(split, read_image_targets(path), Path(path))
        for name in (TARGETS_FILES["detection"], TARGETS_FILES["localization"]):
            p = self.root / name
            if split == self.preset.test_split and p.is_file():
                listed = [t for t in read_image_targets(p) if self.scene_dir(split, t.scene_id).is_dir()]
                return self._listed_images(split, listed, p)
        return self.every_image(split)

    def task(self, split: str | None = None, path: str | Path | None = None, task: str | None = None) -> str:
        """The task of a run: ``task`` if given (checked against ``path``, see :func:`targets_task`), else
        the targets file's: ``path``, else for the test split ROOT/test_targets_bop19.json
        (localization), else ROOT/test_targets_bop24.json (detection); localization when neither is."""
        split = split or self.preset.test_split
        if path is not None:
            return targets_task(path, task)
        if task is not None:
            if task not in TASKS:
                raise input_error("--task", f"unknown task {task!r}; choose {' or '.join(TASKS)}")
            return task
        for name in (TARGETS_FILES["localization"], TARGETS_FILES["detection"]):
            if split == self.preset.test_split and (self.root / name).is_file():
                return file_task(self.root / name)
        return "localization"

    def every_image(self, split: str) -> list[ImageTarget]:
        """Every image of ``split`` with GT, as 6D detection targets (``--all``)."""
        return [
            ImageTarget(sid, im) for sid in self.scene_ids(split) for im in sorted(self.scene_gt(split, sid))
        ]

    def _listed_images(self, split: str, targets: list[_T], source: Path) -> list[_T]:
        """``targets`` from the file ``source``, refused when one names an image the split does not have
        (no scene folder, or no scene_camera.json entry): every command says so alike, before any work."""
        images: dict[int, set[int]] = {}
        for t in targets:
            if t.scene_id not in images:
                scene = self.scene_dir(split, t.scene_id)
                if not scene.is_dir():
                    raise input_error(source, f"scene {t.scene_id} image {t.im_id}: no scene folder {scene}")
                images[t.scene_id] = set(self.scene_camera(split, t.scene_id))
            if t.im_id not in images[t.scene_id]:
                camera = self.scene_dir(split, t.scene_id) / self.file_name("scene_camera.json")
                raise input_error(
                    source,
                    f"scene {t.scene_id} image {t.im_id}: no such image ({camera} does not list it)",
                )
        return targets

    def all_targets(self, split: str, visib_min: float | None = None) -> list[Target]:
        """One target per (scene, image, object) over every GT instance of ``split``; ``visib_min``: over
        those with visib_fract ≥ it (every instance of a scene without scene_gt_info.json)."""
        out = []
        for sid in self.scene_ids(split):
            infos = self.scene_gt_info(split, sid) if visib_min is not None else None
            for im_id, poses in sorted(self.scene_gt(split, sid).items()):
                counts: dict[int, int] = {}
                shown = (infos or {}).get(im_id)
                for j, p in enumerate(poses):
                    if shown is None or j >= len(shown) or shown[j].visib_fract >= visib_min:
                        counts[p.obj_id] = counts.get(p.obj_id, 0) + 1
                out += [Target(sid, im_id, o, n) for o, n in sorted(counts.items())]
        return out
