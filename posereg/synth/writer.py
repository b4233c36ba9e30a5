"""Write a complete synthetic BOP dataset: models, train/test splits, GT, GT info and test targets.

Every image is an independent tabletop (docs/SYNTH.md, "Scenes"), drawn from its own generator seeded by
(seed, split, scene, image), so results do not depend on the order of generation. This module only
orchestrates: the meshes come from :mod:`~posereg.synth.meshes`, their resting poses from
:mod:`~posereg.synth.placement`, each tabletop from :mod:`~posereg.synth.scene` (its
:class:`~posereg.synth.scene.SceneSettings`), its images from :mod:`~posereg.synth.render`, and the files
from :mod:`~posereg.synth.layout`. The names these modules held here before remain importable from here.
"""

from __future__ import annotations

import os
import shutil
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posereg import outputs
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError, input_error
from posereg.fsutil import one_sync
from posereg.geometry.render import DepthRenderer
from posereg.synth import layout, meshes, placement, render
from posereg.synth import scene as scenes
from posereg.synth.layout import (
    DEPTH_SCALE,
    replace_dir,
    write_camera,
    write_image,
    write_image_targets,
    write_models,
    write_scene,
    write_targets,
)
from posereg.synth.meshes import load_models, make_models
from posereg.synth.noise import SensorNoise
from posereg.synth.paint import paint_mesh
from posereg.synth.placement import stable_rotations
from posereg.synth.render import Colours, model_colour, render_image, scene_rgb
from posereg.synth.scene import CLUTTERED, IMAGE_SIZE, LM_K, Placed, SceneSettings, sample_scene

__all__ = [
    "CLUTTERED",
    "DEPTH_SCALE",
    "IMAGE_SIZE",
    "LM_K",
    "Placed",
    "SceneSettings",
    "generate_dataset",
    "load_models",
    "make_models",
    "model_colour",
    "sample_scene",
    "scene_rgb",
    "stable_rotations",
]


# the private names this module held before the split, for code written against them (same signatures)
_Placed, _look_at, _distractor = Placed, scenes.look_at, scenes.distractor
_models_info_entry, _turn_onto, _inside_convex = (
    meshes.models_info_entry,
    placement._turn_onto,
    placement._inside_convex,
)
_bbox, _bbox_projected, _silhouette = render.bbox, render._bbox_projected, render.silhouette
_shade, _Colour, _colour_image = render.flat_shade, render.Colours, render._colour_image
_write_rgb, _copy_file, _texture_files = layout.write_rgb, layout.copy_file, layout._texture_files
_write_models, _replace_dir = write_models, replace_dir


def _paint_models(models: Sequence[ObjectModel], seed: int, n_asymmetric: int) -> None:
    """Paint procedural models (:func:`~posereg.synth.paint.paint_mesh`), each from its own generator; the
    symmetric ones (after the first ``n_asymmetric``) get 3–5 logos, so that colour breaks their symmetry."""
    for k, m in enumerate(models):
        logos = (1, 4) if k < n_asymmetric else (3, 5)
        m.painted = paint_mesh(m.vertices, m.faces, np.random.default_rng([seed, 0xC1, k]), logos=logos)


def _per_split(value: int | Mapping[str, int], split: str, what: str) -> int:
    n = value.get(split, 0) if isinstance(value, Mapping) else value
    if int(n) != n or n < 0:
        raise PoseregError(f"{what} must be a non-negative integer, got {n!r} for split {split}")
    return int(n)


def _plan(
    splits: Sequence[str], scenes: int | Mapping[str, int], images_per_scene: int | Mapping[str, int]
) -> dict[str, tuple[int, int]]:
    """split → (scenes, images per scene), refused when nothing is to be generated."""
    if not splits:
        raise PoseregError("no splits to generate")
    plan = {
        s: (_per_split(scenes, s, "scenes"), _per_split(images_per_scene, s, "images_per_scene"))
        for s in splits
    }
    if sum(a * b for a, b in plan.values()) == 0:
        raise PoseregError("nothing to generate: every split has 0 scenes or 0 images")
    return plan


def _models(
    models_dir: Path | None, obj_ids: Sequence[int] | None, n_objects: int, symmetric_objects: int, seed: int
) -> list[ObjectModel]:
    """The models to place: those of ``models_dir`` (only ``obj_ids`` if given; an id listed k times is
    placed as k models, so that an image can hold k instances of it), or ``n_objects`` procedural ones and
    ``symmetric_objects`` symmetric ones after them."""
    if int(symmetric_objects) != symmetric_objects or symmetric_objects < 0:
        raise PoseregError(f"symmetric_objects must be a non-negative integer, got {symmetric_objects!r}")
    if models_dir is not None:
        if symmetric_objects:
            raise PoseregError("symmetric_objects are procedural: they cannot join a models folder")
        models = load_models(models_dir)
        if obj_ids is not None:
            missing = sorted(set(obj_ids) - {m.obj_id for m in models})
            if missing:
                raise input_error(models_dir, f"has no models for obj_id {missing}")
            models = [m for m in models for _ in range(list(obj_ids).count(m.obj_id))]
        return models
    if n_objects < 1:
        raise PoseregError(f"n_objects must be at least 1, got {n_objects}")
    models = make_models(n_objects, np.random.default_rng([seed, 0x0B]))
    sym_rng = np.random.default_rng([seed, 0x5B])
    return models + make_models(int(symmetric_objects), sym_rng, symmetric=True, first_id=n_objects + 1)


@dataclass(frozen=True)
class _Generator:
    """What every image of a dataset is drawn with."""

    models: list[ObjectModel]
    colours: np.ndarray  # (O, 3) flat albedo per model
    painted: Colours | None  # the models' colour (None: flat albedo, colour off)
    renderer: DepthRenderer
    noise: SensorNoise | None
    stable: Mapping[int, tuple[np.ndarray, np.ndarray]] | None
    scene: SceneSettings
    seed: int
    visibility: tuple[float, float]  # (lo, hi) visib_fract of a test target
    sensor: str | None = None  # the test split's files named per sensor (scene_camera_<sensor>.json, …)

    def write_scene(
        self, scene_dir: Path, split: str, scene_id: int, n_images: int, on_image: Callable[[], None]
    ) -> tuple[int, list[dict]]:
        """Render and write one scene's images; (instances, test targets). ``on_image()`` after each."""
        tag = zlib.crc32(split.encode())
        sensor = self.sensor if split == "test" else None  # train stays classic, as BOP24's train_pbr
        scene_gt, scene_info, scene_cam = {}, {}, {}
        n_inst, targets = 0, []
        lo, hi = self.visibility
        for im_id in range(n_images):
            rng = np.random.default_rng([self.seed, tag, scene_id, im_id])
            crng = np.random.default_rng([self.seed, tag, scene_id, im_id, 0xC2])  # colour draws only
            colour = None if self.painted is None else (self.painted, crng)
            image = render_image(
                self.models, self.colours, self.renderer, self.noise, rng, self.stable, self.scene, colour
            )
            gts, infos, cam = write_image(scene_dir, im_id, image, sensor)
            scene_gt[str(im_id)], scene_info[str(im_id)], scene_cam[str(im_id)] = gts, infos, cam
            n_inst += len(gts)
            if split == "test":  # one target per object, counting its instances in the visibility range
                shown = [
                    g["obj_id"] for g, info in zip(gts, infos, strict=True) if lo <= info["visib_fract"] <= hi
                ]
                targets += [
                    {"im_id": im_id, "inst_count": shown.count(o), "obj_id": o, "scene_id": scene_id}
                    for o in dict.fromkeys(shown)
                ]
            on_image()
        write_scene(scene_dir, scene_cam, scene_gt, scene_info, sensor)
        return n_inst, targets


def _check_out(out: Path, overwrite: bool, models_dir: str | Path | None) -> None:
    if out.exists() and not out.is_dir():
        raise input_error(out, "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise input_error(out, "folder exists and is not empty (choose another or allow overwriting)")
    # never over its own models; overwrite only a dataset posereg made (its marker), never a user's folder
    outputs.check(
        [("models_dir", models_dir)], [outputs.folder("out", out, ("*",), ("*",) if overwrite else ())]
    )


def generate_dataset(
    out: str | Path,
    models_dir: str | Path | None = None,
    scenes: int | Mapping[str, int] = 2,
    images_per_scene: int | Mapping[str, int] = 10,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    splits: Sequence[str] = ("train", "test"),
    n_objects: int = 5,
    noise: SensorNoise | None = SensorNoise(),
    overwrite: bool = False,
    table_top: bool = False,
    visibility: tuple[float, float] | None = None,
    obj_ids: Sequence[int] | None = None,
    colour: bool = True,
    symmetric_objects: int = 0,
    scene: SceneSettings | None = None,
    sensor: str | None = None,
    bop24_targets: bool = False,
) -> dict:
    """Write a synthetic BOP dataset to ``out`` and return a summary.

    ``models_dir``: a BOP models folder instead of ``n_objects`` procedural objects (its models_info.json,
    symmetries included, is copied; a sibling ``models_eval/`` too). ``scenes`` / ``images_per_scene``: one
    number for every split, or ``{split: n}``. ``noise=None``: perfect depth and exact masks. ``progress(done,
    total)`` after every image. ``table_top``: objects rest on their stable poses (:func:`stable_rotations`);
    ``visibility`` (lo, hi): test targets are the instances with lo ≤ visib_fract ≤ hi only (default: BOP's
    ≥ 0.1); ``obj_ids``: only these models of ``models_dir``. ``colour``: painted models and a lit RGB
    (``False``: one flat colour per object, colourless PLY; depth, masks and GT are the same bytes either
    way); ``symmetric_objects``: that many shape-symmetric boxes and cans after the procedural objects,
    told apart only by colour. ``scene``: occluders and camera elevation (default: :data:`CLUTTERED` when
    ``visibility`` is given, else ``SceneSettings()``). ``sensor``: the test split in BOP24's per-sensor
    layout (scene_camera_<sensor>.json, depth_<sensor>/, …); ``bop24_targets``: also
    test_targets_bop24.json, every test image (6D detection). Built in a hidden sibling folder, moved into
    place when complete, marked as posereg's (``outputs.MARKER``); a non-empty ``out`` is refused unless
    ``overwrite`` and marked. Summary: ``{"out", "objects", "splits": {split: {"scenes", "images",
    "instances"}}, "targets", "seconds"}``.
    """
    t0 = time.perf_counter()
    out = Path(out)
    _check_out(out, overwrite, models_dir)
    layout.check_sensor(sensor)
    plan = _plan(splits, scenes, images_per_scene)
    models_dir = Path(models_dir) if models_dir is not None else None
    models = _models(models_dir, obj_ids, n_objects, symmetric_objects, seed)
    colours = np.random.default_rng([seed, 0xC0]).uniform(0.35, 1.0, size=(len(models), 3))  # (O, 3) albedo
    if colour and models_dir is None:
        _paint_models(models, seed, n_objects)
    lo, hi = visibility if visibility is not None else (0.1, 1.0)
    if not 0.0 <= lo < hi <= 1.0:
        raise PoseregError(f"visibility range must satisfy 0 <= lo < hi <= 1, got {lo}, {hi}")
    gen = _Generator(
        models,
        colours,
        Colours.of(models, colours) if colour else None,
        DepthRenderer(LM_K, *IMAGE_SIZE),
        noise,
        {i: stable_rotations(m) for i, m in enumerate(models)} if table_top else None,
        scene if scene is not None else CLUTTERED if visibility is not None else SceneSettings(),
        seed,
        (lo, hi),
        sensor,
    )
    summary = _write_dataset(out, gen, plan, models_dir, progress, bop24_targets)
    seconds = time.perf_counter() - t0
    return {"out": str(out), "objects": [m.obj_id for m in models], **summary, "seconds": seconds}


def _write_dataset(
    out: Path,
    gen: _Generator,
    plan: dict[str, tuple[int, int]],
    models_dir: Path | None,
    progress: Callable[[int, int], None] | None,
    bop24_targets: bool = False,
) -> dict:
    """Write the dataset in a hidden sibling folder, then move it to ``out``; {"splits", "targets"}."""
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    total, done = sum(a * b for a, b in plan.values()), [0]

    def on_image() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    try:
        with one_sync():  # nothing reads the stage before it is moved into place: one sync for every file
            write_models(stage, gen.models, models_dir)
            outputs.mark(stage, "synthetic BOP dataset")
            write_camera(stage, LM_K, IMAGE_SIZE)
            splits: dict[str, dict] = {}
            targets: list[dict] = []
            for split, (n_scenes, n_images) in plan.items():
                n_inst = 0
                for scene_id in range(n_scenes):
                    scene_dir = stage / split / f"{scene_id:06d}"
                    n, t = gen.write_scene(scene_dir, split, scene_id, n_images, on_image)
                    n_inst, targets = n_inst + n, targets + t
                splits[split] = {"scenes": n_scenes, "images": n_scenes * n_images, "instances": n_inst}
            if "test" in plan:
                write_targets(stage, targets)
                if bop24_targets:
                    n_scenes, n_images = plan["test"]
                    write_image_targets(stage, [(s, i) for s in range(n_scenes) for i in range(n_images)])
        replace_dir(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return {"splits": splits, "targets": len(targets)}
