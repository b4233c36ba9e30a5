"""``posereg prepare``: build the sample cache of a BOP split, or generate the synthetic dataset.

Two forms:

- ``posereg prepare DATASET --root ROOT [--split S] [--out CACHE] ...`` builds the cache of one split
  (:func:`posereg.data.prepare.build_cache`). Default split: the preset's test split. Default ``--out``:
  ``work/cache/DATASET-SPLIT`` under the current folder (never inside the dataset, which may be shared).
- ``posereg prepare synth --out DIR [--models DIR] [--scenes N] [--images-per-scene N] [--seed S]`` (no
  ``--root``) writes a synthetic BOP dataset with :func:`posereg.synth.generate_dataset`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress
from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, console, progress_bar, seed_option
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output_dir

DEFAULT_CACHE_DIR = Path("work") / "cache"
_GENERATOR_ONLY = (
    "--models",
    "--scenes",
    "--images-per-scene",
    "--overwrite",
    "--table-top",
    "--visibility",
    "--objects",
    "--no-colour",
    "--symmetric-objects",
)
_CACHE_ONLY = ("--split", "--workers", "--n-source", "--n-target", "--voxel", "--max-images")


def _progress() -> Progress:
    return progress_bar("{task.description}")


def _callback(bar: Progress, task) -> Callable[[int, int], None]:
    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return update


def _listing(options: list[str], plural: str = "need", singular: str = "needs") -> str:
    """'--a needs' / '--a, --b need': the start of an error about options given in the wrong form."""
    return f"{', '.join(options)} {plural if len(options) > 1 else singular}"


def _scene_options(visibility: str | None, objects: str | None, models: Path | None) -> dict:
    """--visibility LO,HI and --objects 1,2,… as generate_dataset's arguments."""
    out: dict = {}
    if visibility is not None:
        try:
            lo, hi = (float(v) for v in visibility.split(","))
        except ValueError:
            raise PoseregError(f"--visibility must be LO,HI (two numbers), got {visibility!r}") from None
        out["visibility"] = (lo, hi)
    if objects is not None:
        if models is None:
            raise PoseregError("--objects picks models of --models; give --models too")
        try:
            out["obj_ids"] = [int(v) for v in objects.split(",") if v.strip()]
        except ValueError:
            raise PoseregError(f"--objects must be comma-separated obj_ids, got {objects!r}") from None
    return out


def _generate(
    out: Path,
    models: Path | None,
    scenes: int | None,
    images_per_scene: int | None,
    seed: int,
    overwrite: bool,
    scene_opts: dict | None = None,
) -> None:
    try:
        from posereg.synth import generate_dataset
    except ImportError as e:
        raise PoseregError(f"the synthetic generator is unavailable ({e})") from None
    if models is not None and not models.is_dir():
        raise input_error(models, "models folder not found")
    for name, v in (("--scenes", scenes), ("--images-per-scene", images_per_scene)):
        if v is not None and v < 1:
            raise PoseregError(f"{name} must be >= 1, got {v}")
    kwargs = {k: v for k, v in (("scenes", scenes), ("images_per_scene", images_per_scene)) if v is not None}
    with _progress() as bar:
        task = bar.add_task("rendering images", total=None)
        summary = generate_dataset(
            out,
            models_dir=models,
            seed=seed,
            progress=_callback(bar, task),
            overwrite=overwrite,
            **kwargs,
            **(scene_opts or {}),
        )
    table = Table(title=f"synthetic dataset {out}")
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
    console.print(f"next: posereg prepare synth --root {out} --split train", highlight=False)


def _summary_table(report, out: Path) -> Table:
    from posereg.data.prepare import REASONS

    table = Table(title=f"{report.dataset} {report.split}: {report.n_images} images → {out}")
    table.add_column("instances")
    table.add_column("count", justify="right")
    table.add_column("why")
    table.add_row("[green]kept[/]", str(report.kept), f"{len(report.kept_by_object)} objects")
    for reason, n in report.skipped_by_reason.items():
        table.add_row(f"[yellow]skipped: {reason}[/]", str(n), REASONS[reason])
    return table


def default_root(dataset: str) -> Path:
    """Where a dataset lies without --root: ``$BOP_PATH/<dataset>``, then ``data/bop/<dataset>``."""
    import os

    places = [Path(os.environ["BOP_PATH"]) / dataset] if os.environ.get("BOP_PATH") else []
    places.append(Path("data") / "bop" / dataset)
    for p in places:
        if p.is_dir():
            return p
    tried = " nor ".join(str(p) for p in places)
    hint = "" if os.environ.get("BOP_PATH") else " ($BOP_PATH is not set)"
    raise PoseregError(f"prepare {dataset}: no --root given and neither {tried} exists{hint}")


@app.command()
def prepare(
    dataset: str = typer.Argument(..., help="tudl | lm | lmo | ycbv | synth"),
    root: Path | None = typer.Option(
        None, "--root", help="the dataset's BOP folder (default: $BOP_PATH/DATASET, then data/bop/DATASET)"
    ),
    split: str | None = typer.Option(None, "--split", help="split folder (default: the test split)"),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="cache folder (default work/cache/DATASET-SPLIT); synth without --root: dataset",
    ),
    workers: int | None = typer.Option(None, "--workers", help="processes over images (default 1)"),
    seed: Annotated[int, seed_option("seed of every random draw")] = 0,
    n_source: int | None = typer.Option(None, "--n-source", help="source points M (default 1024)"),
    n_target: int | None = typer.Option(None, "--n-target", help="target points N (default 768)"),
    voxel: float | None = typer.Option(None, "--voxel", help="voxel size in mm (default 14.142)"),
    max_images: int | None = typer.Option(None, "--max-images", help="at most N images, evenly spread"),
    models: Path | None = typer.Option(None, "--models", help="synth: a BOP models folder to use"),
    scenes: int | None = typer.Option(None, "--scenes", help="synth: scenes per split"),
    images_per_scene: int | None = typer.Option(None, "--images-per-scene", help="synth: images per scene"),
    overwrite: bool = typer.Option(False, "--overwrite", help="synth: replace an existing dataset at --out"),
    table_top: bool = typer.Option(
        False, "--table-top", help="synth: objects rest on their stable poses (as in real scenes)"
    ),
    visibility: str | None = typer.Option(
        None,
        "--visibility",
        help="synth: LO,HI — test targets only the instances this visible (e.g. 0.3,0.7)",
    ),
    objects: str | None = typer.Option(
        None, "--objects", help="synth with --models: only these obj_ids (1,2,…)"
    ),
    colour: bool = typer.Option(
        True,
        "--colour/--no-colour",
        help="synth: painted models and a lit RGB with exposure and white balance (--no-colour: one flat "
        "colour per object, colourless PLYs; depth, masks and GT are the same bytes either way)",
    ),
    symmetric_objects: int | None = typer.Option(
        None,
        "--symmetric-objects",
        help="synth: N more objects, boxes and cans symmetric in shape, told apart only by their print",
    ),
) -> None:
    """Build the (source, target, GT pose) sample cache of one split; or make the synthetic dataset."""
    from posereg.bop.dataset import PRESETS

    if dataset not in PRESETS:
        raise PoseregError(f"unknown dataset '{dataset}' (known: {', '.join(PRESETS)})")
    cache_opts = (split, workers, n_source, n_target, voxel, max_images)
    if dataset == "synth" and root is None:
        given = [n for n, v in zip(_CACHE_ONLY, cache_opts, strict=True) if v is not None]
        if given:
            raise PoseregError(f"{_listing(given)} --root (they build a cache, not a synthetic dataset)")
        if out is None:
            raise PoseregError(
                "prepare synth needs --out DIR (to write the dataset) or --root (to build a cache)"
            )
        replaced = ("*",) if overwrite else ()
        outputs.check([("--models", models)], [outputs.folder("--out", out, ("*",), replaced)])
        check_output_dir(out, "--out")
        if symmetric_objects is not None and (symmetric_objects < 0 or models is not None):
            raise PoseregError(
                "--symmetric-objects must be >= 0, and applies to procedural objects (no --models)"
            )
        scene_opts = {"table_top": table_top, "colour": colour, **_scene_options(visibility, objects, models)}
        if symmetric_objects:
            scene_opts["symmetric_objects"] = symmetric_objects
        _generate(out, models, scenes, images_per_scene, seed, overwrite, scene_opts)
        return
    if root is None:
        root = default_root(dataset)
    synth_opts = (
        models,
        scenes,
        images_per_scene,
        overwrite or None,
        table_top or None,
        visibility,
        objects,
        None if colour else False,
        symmetric_objects,
    )
    given = [n for n, v in zip(_GENERATOR_ONLY, synth_opts, strict=True) if v is not None]
    if given:
        only = _listing(given, "only apply", "only applies")
        raise PoseregError(f"{only} to `prepare synth --out DIR` (without --root)")
    workers = 1 if workers is None else workers
    _build(dataset, root, split, out, workers, seed, n_source, n_target, voxel, max_images)


def _build(
    dataset: str,
    root: Path,
    split: str | None,
    out: Path | None,
    workers: int,
    seed: int,
    n_source: int | None,
    n_target: int | None,
    voxel: float | None,
    max_images: int | None,
) -> None:
    import dataclasses
    import math

    from posereg.bop.dataset import BopDataset
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache, save_report
    from posereg.geometry.clouds import CloudParams

    counts = (
        ("--workers", workers),
        ("--n-source", n_source),
        ("--n-target", n_target),
        ("--max-images", max_images),
    )
    for name, v in counts:
        if v is not None and v < 1:
            raise PoseregError(f"{name} must be >= 1, got {v}")
    if voxel is not None and not (math.isfinite(voxel) and voxel > 0):
        raise PoseregError(f"--voxel must be a positive number of mm, got {voxel}")
    given = {"n_source": n_source, "n_target": n_target, "voxel_mm": voxel}
    params = dataclasses.replace(CloudParams(), **{k: v for k, v in given.items() if v is not None})
    ds = BopDataset(root, dataset)
    split = split or ds.preset.test_split
    out = out or DEFAULT_CACHE_DIR / f"{dataset}-{split}"
    outputs.check(
        [("--root", root)], [outputs.folder("--out", out, ("meta.json", "samples.npz", "report.json"))]
    )
    check_output_dir(out, "--out")  # before the images are read, not when the cache is saved
    with _progress() as bar:
        task = bar.add_task(f"{dataset} {split}", total=None)
        cache, report = build_cache(
            ds,
            split,
            params=params,
            seed=seed,
            workers=workers,
            progress=_callback(bar, task),
            max_images=max_images,
        )
    console.print(_summary_table(report, out))
    if report.kept == 0:
        raise input_error(ds.root / split, "no instance kept; nothing written")
    try:
        save_cache(out, cache)
        save_report(out / "report.json", report)
    except OSError as e:
        raise input_error(out, f"cannot write the cache ({e.strerror or e})") from None
    n_obj = len(cache.source_pools)
    console.print(f"wrote {len(cache)} samples of {n_obj} objects to {out}", highlight=False)
