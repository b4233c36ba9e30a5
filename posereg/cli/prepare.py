"""``posereg prepare``: build the sample cache of a BOP split.

``posereg prepare DATASET --root ROOT [--split S] [--out CACHE] ...`` builds the cache of one split
(:func:`posereg.data.prepare.build_cache`). Default split: the preset's test split. Default ``--out``:
``work/cache/DATASET-SPLIT`` under the current folder (never inside the dataset, which may be shared).
``posereg prepare synth --out DIR ...`` (no ``--root``) is kept as an alias of ``posereg synth``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import typer
from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, check_seed, console, progress_bar
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.cli.synth import SynthSettings, generate, progress_callback
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output_dir
from posereg.settings import fields, setting, workers

DEFAULT_CACHE_DIR = Path("work") / "cache"
_CACHE_ONLY = ("split", "workers", "n_source", "n_target", "voxel", "max_images")


@dataclass(frozen=True)
class PrepareSettings(SynthSettings):
    """A split's sample cache (the generator's settings, hidden here, serve the ``prepare synth`` alias)."""

    root: Path | None = setting(
        None, "The dataset's BOP folder (default: $BOP_PATH/DATASET, then data/bop/DATASET)."
    )
    split: str | None = setting(None, "Split folder (default: the test split).")
    out: Path | None = setting(
        None, "Cache folder (default work/cache/DATASET-SPLIT); `prepare synth` without --root: the dataset."
    )
    workers: int = workers("build the images' target clouds (processes)")
    n_source: int | None = setting(None, "Source points M (default 1024).")
    n_target: int | None = setting(None, "Target points N (default 768).")
    voxel: float | None = setting(None, "Voxel size in mm (default 14.142).")
    max_images: int | None = setting(None, "At most N images, evenly spread.")


def _listing(options: list[str], plural: str = "need", singular: str = "needs") -> str:
    """'--a needs' / '--a, --b need': the start of an error about options given in the wrong form."""
    return f"{', '.join(options)} {plural if len(options) > 1 else singular}"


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


@app.command(cls=SettingsCommand)
@with_settings(PrepareSettings, "prepare", shown=("root", "split", "out", "workers", "seed", "max_images"))
def prepare(
    settings: PrepareSettings,
    dataset: str = typer.Argument(..., help="A BOP dataset with depth (lm, lmo, tless, ycbv, …) or synth."),
    config_file: Path | None = None,
) -> None:
    """Build the (source, target, GT pose) sample cache of one split (`prepare synth --out` = `synth`)."""
    from posereg.bop.dataset import PRESETS, refuse_no_depth

    s = settings
    check_seed(s.seed)
    refuse_no_depth(dataset)
    if dataset not in PRESETS:
        raise PoseregError(f"unknown dataset '{dataset}' (known: {', '.join(PRESETS)})")
    if dataset == "synth" and s.root is None:
        unset = PrepareSettings()
        given = [flag(k) for k in _CACHE_ONLY if getattr(s, k) != getattr(unset, k)]
        if given:
            raise PoseregError(f"{_listing(given)} --root (they build a cache, not a synthetic dataset)")
        if s.out is None:
            raise PoseregError(
                "prepare synth needs --out DIR (to write the dataset) or --root (to build a cache)"
            )
        generate(s, config_file)
        return
    root = s.root if s.root is not None else default_root(dataset)
    defaults = SynthSettings()
    generator_only = [f.name for f in fields(SynthSettings) if f.name not in ("out", "seed")]
    given = [flag(k) for k in generator_only if getattr(s, k) != getattr(defaults, k)]
    if given:
        only = _listing(given, "only apply", "only applies")
        raise PoseregError(f"{only} to `prepare synth --out DIR` (without --root)")
    workers = s.workers
    reads = [("--root", root), ("--config", config_file)]
    _build(
        dataset, root, s.split, s.out, workers, s.seed, s.n_source, s.n_target, s.voxel, s.max_images, reads
    )


def flag(name: str) -> str:
    """A setting's command-line spelling (``n_source`` → ``--n-source``; a switch on by default: --no-x)."""
    (f,) = [f for f in fields(PrepareSettings) if f.name == name]
    if f.default is True:
        return "--no-" + name.replace("_", "-")
    return "--" + name.replace("_", "-")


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
    reads: list,
) -> None:
    import dataclasses
    import math

    from posereg.bop.dataset import BopDataset
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache, save_report
    from posereg.geometry.clouds import CloudParams

    if workers < 0:
        raise PoseregError(f"--workers must be >= 0, got {workers}")
    counts = (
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
    outputs.check(reads, [outputs.folder("--out", out, ("meta.json", "samples.npz", "report.json"))])
    check_output_dir(out, "--out")  # before the images are read, not when the cache is saved
    with progress_bar("{task.description}") as bar:
        task = bar.add_task(f"{dataset} {split}", total=None)
        cache, report = build_cache(
            ds,
            split,
            params=params,
            seed=seed,
            workers=workers,
            progress=progress_callback(bar, task),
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
