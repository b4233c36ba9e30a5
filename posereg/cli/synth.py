"""``posereg synth``: generate a synthetic BOP dataset (``posereg prepare synth --out DIR`` is its alias).

    posereg synth --out DIR [--models DIR] [--scenes N] [--images-per-scene N] [--seed S] [--overwrite]

Procedural (or a models folder's) objects rendered with Open3D ray casting and a depth-sensor noise model
(:func:`posereg.synth.generate_dataset`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rich.progress import Progress
from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, check_seed, console, progress_bar
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output_dir
from posereg.settings import setting


@dataclass(frozen=True)
class SynthSettings:
    """What the generator makes: objects, scenes, images per scene, and how they are composed."""

    out: Path | None = setting(None, "Folder of the new dataset; required.", everyday=True)
    models: Path | None = setting(
        None, "A BOP models folder to use (default: procedural objects).", everyday=True
    )
    scenes: int | None = setting(None, "Scenes per split.", everyday=True)
    images_per_scene: int | None = setting(None, "Images per scene.", everyday=True)
    seed: int = setting(0, "Seed of every random draw.", everyday=True)
    overwrite: bool = setting(
        False, "Replace an existing dataset at --out (one posereg made).", flag="--overwrite", everyday=True
    )
    table_top: bool = setting(
        False, "Objects rest on their stable poses (as in real scenes).", flag="--table-top", everyday=True
    )
    visibility: str | None = setting(
        None, "LO,HI: test targets only the instances this visible (e.g. 0.3,0.7).", everyday=True
    )
    objects: str | None = setting(
        None, "With --models: only these obj_ids (1,2,…); an id listed twice can be in an image twice."
    )
    colour: bool = setting(
        True,
        "Painted models and a lit RGB with exposure and white balance (--no-colour: one flat colour per "
        "object, colourless PLYs; depth, masks and GT are the same bytes either way).",
        everyday=True,
    )
    symmetric_objects: int | None = setting(
        None,
        "N more objects, boxes and cans symmetric in shape, told apart only by their print.",
        everyday=True,
    )
    sensor: str | None = setting(
        None,
        "NAME: the test split in BOP24's per-sensor layout (scene_camera_NAME.json, depth_NAME/, rgb_NAME/, "
        "mask_NAME/, …), as BOP-Industrial's test sets; train stays classic, as their train_pbr.",
    )
    bop24_targets: bool = setting(
        False,
        "Also write test_targets_bop24.json (6D detection: every test image) beside test_targets_bop19.json.",
        flag="--bop24-targets",
    )


def progress_callback(bar: Progress, task) -> Callable[[int, int], None]:
    """``progress(done, total)`` for a library call, moving ``task`` of ``bar``."""

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return update


def _scene_options(s: SynthSettings) -> dict:
    """--visibility LO,HI, --objects 1,2,… and the switches as generate_dataset's arguments."""
    out: dict = {"table_top": s.table_top, "colour": s.colour}
    if s.sensor is not None:
        from posereg.synth.layout import check_sensor

        check_sensor(s.sensor)
        out["sensor"] = s.sensor
    if s.bop24_targets:
        out["bop24_targets"] = True
    if s.visibility is not None:
        try:
            lo, hi = (float(v) for v in s.visibility.split(","))
        except ValueError:
            raise PoseregError(f"--visibility must be LO,HI (two numbers), got {s.visibility!r}") from None
        out["visibility"] = (lo, hi)
    if s.objects is not None:
        if s.models is None:
            raise PoseregError("--objects picks models of --models; give --models too")
        try:
            out["obj_ids"] = [int(v) for v in s.objects.split(",") if v.strip()]
        except ValueError:
            raise PoseregError(f"--objects must be comma-separated obj_ids, got {s.objects!r}") from None
    if s.symmetric_objects is not None and (s.symmetric_objects < 0 or s.models is not None):
        raise PoseregError(
            "--symmetric-objects must be >= 0, and applies to procedural objects (no --models)"
        )
    if s.symmetric_objects:
        out["symmetric_objects"] = s.symmetric_objects
    for name, v in (("--scenes", s.scenes), ("--images-per-scene", s.images_per_scene)):
        if v is not None and v < 1:
            raise PoseregError(f"{name} must be >= 1, got {v}")
    sizes = (("scenes", s.scenes), ("images_per_scene", s.images_per_scene))
    return {**out, **{k: v for k, v in sizes if v is not None}}


def generate(s: SynthSettings, config_file: Path | None = None) -> None:
    """Check the outputs, generate the dataset with a progress bar, print what was made."""
    check_seed(s.seed)
    if s.out is None:
        raise PoseregError("give the new dataset's folder with --out DIR")
    replaced = ("*",) if s.overwrite else ()
    outputs.check(
        [("--models", s.models), ("--config", config_file)],
        [outputs.folder("--out", s.out, ("*",), replaced)],
    )
    check_output_dir(s.out, "--out")
    opts = _scene_options(s)
    try:
        from posereg.synth import generate_dataset
    except ImportError as e:
        raise PoseregError(f"the synthetic generator is unavailable ({e})") from None
    if s.models is not None and not s.models.is_dir():
        raise input_error(s.models, "models folder not found")
    with progress_bar("{task.description}") as bar:
        task = bar.add_task("rendering images", total=None)
        summary = generate_dataset(
            s.out,
            models_dir=s.models,
            seed=s.seed,
            progress=progress_callback(bar, task),
            overwrite=s.overwrite,
            **opts,
        )
    table = Table(title=f"synthetic dataset {s.out}")
    table.add_column("item")
    table.add_column("value", justify="right")
    for k, v in summary.items():
        if isinstance(v, dict):  # e.g. {"train": {"scenes": 2, "images": 40, "instances": 160}, ...}
            for sub, sv in v.items():
                text = ", ".join(f"{a} {b}" for a, b in sv.items()) if isinstance(sv, dict) else str(sv)
                table.add_row(f"{k} {sub}", text)
        else:
            table.add_row(str(k), f"{v:.1f}" if isinstance(v, float) else str(v))
    console.print(table)
    console.print(f"next: posereg prepare synth --root {s.out} --split train", highlight=False)


@app.command(cls=SettingsCommand)
@with_settings(SynthSettings, "synth")
def synth(settings: SynthSettings, config_file: Path | None = None) -> None:
    """Generate a synthetic BOP dataset: procedural (or given) objects, rendered depth, masks, RGB and GT."""
    generate(settings, config_file)
