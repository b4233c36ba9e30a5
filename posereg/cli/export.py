"""``posereg bop-export``: run a method over a BOP split and write the results CSV.

    posereg bop-export --root BOP_ROOT --dataset DS --method ransac+icp --out RESULTS.csv [--task detection]

Resumable: targets done (RESULTS.csv.json records them, each row's fingerprint, the method, its options
and the checkpoint's hash) are skipped; a CSV made by another run, or holding rows it did not write, is
refused; targets whose rows were deleted or whose input was missing are redone. Bad instances are failures
(no row), not errors. 6D detection (a bop24 targets file or ``--task``): every instance of each target
image, by ``--detections`` or the GT masks as an oracle (labelled so), each image's best 100 rows kept.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from rich.table import Table

from posereg import outputs
from posereg.bop.targets import read_task_targets
from posereg.cli.app import app, check_seed, console, progress_bar
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import PoseregError, input_error
from posereg.export import ExportOptions
from posereg.fsutil import check_output, check_output_dir, write_json
from posereg.methods.base import RegistrationMethod
from posereg.methods.options import MethodSettings
from posereg.settings import setting, to_dict


@dataclass(frozen=True)
class ExportSettings(ExportOptions, MethodSettings):
    """``bop-export``: the split, the results file, the method and the walk (:class:`ExportOptions`)."""

    root: Path | None = setting(None, "BOP dataset root (models/, SPLIT/...); required.", everyday=True)
    dataset: str | None = setting(
        None, "Dataset name: lm | lmo | tudl | ycbv | ... (default: root name).", everyday=True
    )
    split: str | None = setting(None, "Split (default: the dataset's test split).", everyday=True)
    sensor: str | None = setting(
        None,
        "BOP 2024 per-sensor layouts: read scene_camera_NAME, depth_NAME/, mask_visib_NAME/ ... "
        "(default: the dataset's evaluation sensor, e.g. photoneo on ipd; '' for the classic names).",
    )
    out: str | None = setting(
        None, "Results CSV (a folder or PATH/: METHOD_DATASET-SPLIT.csv inside); required.", everyday=True
    )
    json_out: Path | None = setting(
        None, "Also write the run's summary (counts, median ms per instance) as JSON here.", flag="--json"
    )


def provenance(options: MethodSettings, method: RegistrationMethod) -> dict:
    """What, besides the dataset, decides the rows: the options that change poses and the checkpoint's
    SHA-256 (not its path: a retrained best.pt at the same path is another method)."""
    ckpt = method_checkpoint(method)
    return {
        "options": options.provenance(),
        "checkpoint_sha256": None if ckpt is None else file_sha256(ckpt),
    }


def method_checkpoint(method: RegistrationMethod) -> Path | None:
    """The checkpoint file of a learned method, or of the method a refinement wraps; None otherwise."""
    m: object | None = method
    while m is not None:
        if getattr(m, "checkpoint", None) is not None:
            return Path(m.checkpoint)
        m = getattr(m, "method", None)
    return None


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def task_note(detections: Path | None) -> str:
    """The detection task's line before the run: which detector, the oracle named as such."""
    from posereg.export import ORACLE

    found = f"the detections in {detections}" if detections is not None else ORACLE
    return f"6D detection (BOP 2024): every instance in each target image, found by {found}"


def _reason_kind(reason: str) -> str:
    """A failure message without its 'scene … image … obj …:' prefix, for grouping."""
    return reason.rsplit(": ", 1)[-1]


@app.command("bop-export", cls=SettingsCommand)
@with_settings(ExportSettings, "bop-export")
def bop_export(settings: ExportSettings, config_file: Path | None = None) -> None:
    """Estimate every target of a BOP split and write a BOP19 results CSV (with per-image time)."""
    from posereg import diskcache
    from posereg.bop.dataset import BopDataset
    from posereg.bop.results import method_file_name
    from posereg.export import ORACLE, export_dataset, lock_path, sidecar_path
    from posereg.geometry.plausibility import UNITS

    s = settings
    root, out, json_out, targets, detections = s.root, s.out, s.json_out, s.targets, s.detections
    if root is None or out is None:
        raise input_error(None, "give the dataset with --root BOP_ROOT and the results file with --out")
    check_seed(s.seed)
    diskcache.use(s.cache_dir)
    folder = out.endswith(("/", os.sep)) or Path(out).is_dir()
    reads = [
        ("--root", root),
        ("--targets", targets),
        ("--detections", detections),
        ("--config", config_file),
    ]
    reads += s.reads()

    def no_overwrite(csv: Path) -> None:  # the CSV, its record and its lock: none onto an input
        writes = [outputs.file("--out", p) for p in (csv, sidecar_path(csv), lock_path(csv))]
        outputs.check(reads, [*writes, outputs.file("--json", json_out)])

    if not folder:  # a folder's CSV is named after the method: checked once it is built
        no_overwrite(Path(out))
    (check_output_dir if folder else check_output)(Path(out), "--out")
    if json_out is not None:
        check_output(json_out, "--json")
    ds = BopDataset(root, s.dataset, sensor=s.sensor)
    split = s.split or ds.preset.test_split
    ds.split_dir(split)  # fail early, with the path, on a wrong split
    console.print(ds.preset_note(split), highlight=False, soft_wrap=True)
    task = ds.task(split, targets, s.task)  # a detection file with --task localization: one line
    if targets is not None:  # fail early on a bad targets file
        read_task_targets(targets, task)
    if task == "detection":
        console.print(task_note(detections), highlight=False, soft_wrap=True)
    if detections is not None:
        from posereg.bop.detections import read_detections

        read_detections(detections)  # fail early on a bad detections file
    meth = s.build()
    out_csv = Path(out)
    if folder:
        out_csv = out_csv / method_file_name(meth.name, ds.name, split)
        no_overwrite(out_csv)

    with progress_bar("[bold]{task.description}", remaining=True, transient=False) as bar:
        task = bar.add_task(f"{meth.name} on {ds.name}/{split}", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        report = export_dataset(
            ds,
            split,
            meth,
            out_csv,
            s,
            progress=progress,
            provenance=provenance(s, meth),
            settings=to_dict(s),
        )

    summary = Table(title=f"{meth.name} → {out_csv}", show_header=False)
    summary.add_row("images", f"{report.n_images} done, {report.n_images_skipped} done before (resumed)")
    summary.add_row("targets", str(report.n_targets))
    summary.add_row("instances", f"{report.n_instances} attempted, {report.n_rows} rows written")
    if report.task == "detection":
        summary.add_row("task", "6D detection (BOP 2024): every instance found in each target image")
        summary.add_row("detector", ORACLE if report.oracle else f"{detections}")
        if report.n_empty:
            summary.add_row("", f"{report.n_empty} target images with nothing detected")
        if report.n_cut:
            summary.add_row(
                "cut", f"{report.n_cut} estimates beyond their image's top {report.max_per_image}"
            )
    summary.add_row("colour", "matched (rgb/ or gray/)" if report.colour else "not used (depth only)")
    summary.add_row("failures", str(len(report.failures)))
    if report.n_redone:
        summary.add_row("redone", f"{report.n_redone} targets whose rows were gone from the CSV")
    if report.n_waiting:
        summary.add_row("waiting", f"{report.n_waiting} targets miss an input file: retried on the next run")
    for reason, n in Counter(_reason_kind(f.reason) for f in report.failures).most_common(8):
        summary.add_row("", f"{n} × {reason}")
    console.print(summary)

    ms = report.median_ms()
    if ms:
        stages = Table(title="median ms per instance")
        for k in ms:
            stages.add_column(k, justify="right")
        stages.add_row(*(f"{v:.1f}" for v in ms.values()))
        console.print(stages)
    lies = [f for f in report.failures if f.reason.endswith(UNITS)]
    if lies and report.n_rows == 0:  # not one instance that could be registered was plausible
        raise PoseregError(
            f"{root}: {len(lies)} instances fail the plausibility check and none passed, e.g. "
            f"{lies[0].reason} (--force registers them)"
        )
    if json_out is not None:
        write_json(
            json_out,
            {
                "results": str(out_csv),
                "images": report.n_images,
                "images_resumed": report.n_images_skipped,
                "targets": report.n_targets,
                "instances": report.n_instances,
                "rows": report.n_rows,
                "failures": len(report.failures),
                "median_ms": ms,
            },
        )
