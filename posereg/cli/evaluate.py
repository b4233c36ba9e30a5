"""``posereg evaluate``: BOP19 scores (VSD, MSSD, MSPD, AR) and the paper's extras for results CSVs; on a
6D detection task (a test_targets_bop24.json, or ``--task detection``) the BOP24 mAPs instead."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from posereg import outputs
from posereg.bop.results import read_text
from posereg.cli.app import app, check_seed, console, err_console, progress_bar
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import PoseregError
from posereg.fsutil import check_output_dir
from posereg.metrics.bootstrap import DRAWS, DRAWS_RANGE, Interval, ar_difference, ar_interval
from posereg.metrics.protocol import ALL_METRICS, BOP_METRICS
from posereg.settings import setting, workers

if TYPE_CHECKING:
    from posereg.bop.dataset import BopDataset
    from posereg.metrics.evaluate import Scores


def _parse_metrics(text: str) -> list[str]:
    names = [m.strip().lower() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in ALL_METRICS]
    if bad or not names:
        raise PoseregError(
            f"--metrics: unknown metric(s) {','.join(bad) or '(none)'}; choose from {','.join(ALL_METRICS)}"
        )
    return names


def labels(paths: list[Path]) -> list[str]:
    """A distinct label per input: its file stem, with as many parent folders as it takes to tell inputs
    apart (runs/a/x.csv, runs/b/x.csv → a/x, b/x); the same file given twice gets #2, #3."""
    parts = [p.resolve().with_suffix("").parts for p in paths]
    out = []
    for q in parts:
        others = [r for r in parts if r[-1] == q[-1] and r != q]  # same stem, another file
        depth = 1
        while any(r[-depth:] == q[-depth:] for r in others):
            depth += 1
        out.append("/".join(q[-depth:]))
    seen: dict[str, int] = {}
    for i, o in enumerate(out):
        seen[o] = seen.get(o, 0) + 1
        if seen[o] > 1:
            out[i] = f"{o}#{seen[o]}"
    return out


def method_names(names: list[str], paths: list[Path]) -> list[str]:
    """Methods named alike (same CSV prefix) are told apart by their input's label (see :func:`labels`)."""
    return [label if names.count(n) > 1 else n for n, label in zip(names, labels(paths), strict=True)]


def _unique_names(all_scores: list[Scores], paths: list[Path]) -> list[Scores]:
    """The scores with their methods named apart (:func:`method_names`), as new frozen records."""
    names = method_names([s.method for s in all_scores], paths)
    return [replace(s, method=n) for s, n in zip(all_scores, names, strict=True)]


def _print_wide(table) -> None:
    """Print a table at ≥ 120 columns, so no value is cut when stdout is a pipe (rich assumes 80)."""
    old = console.width
    console.width = max(old, 120)
    try:
        console.print(table)
    finally:
        console.width = old


def _intervals(all_scores: list[Scores], draws: int, seed: int) -> dict[str, dict[str, Interval]]:
    """Print AR's interval per method and each method's paired difference from the first; return them
    by method for scores.json. Methods without AR (a BOP metric skipped) are left out."""
    with_ar = [s for s in all_scores if all(m in s.image_counts for m in BOP_METRICS)]
    out: dict[str, dict[str, Interval]] = {}
    if not with_ar:
        return out
    first = with_ar[0]
    n = len(first.image_counts[BOP_METRICS[0]].images)
    console.print(f"AR, 95 % interval over {draws} resamples of the {n} test images:", highlight=False)
    for s in with_ar:
        out[s.method] = {"ar": ar_interval(s, draws, seed=seed)}
        line = f"  {s.method}: {out[s.method]['ar']}"
        if s is not first:
            try:
                d = ar_difference(s, first, draws, seed=seed)
            except PoseregError as e:
                line += f"  (no paired difference: {e})"
            else:
                out[s.method][f"ar_minus_{first.method}"] = d
                line += f"  − {first.method}: {d.signed()} ({d.verdict}, paired)"
        console.print(line, highlight=False, soft_wrap=True)
    return out


@dataclass(frozen=True)
class EvaluateSettings:
    """``evaluate``: the dataset to score against, which metrics, and where the scores go."""

    root: Path | None = setting(
        None, "BOP dataset root (holds models/, models_eval/, SPLIT/); required.", everyday=True
    )
    dataset: str | None = setting(None, "Dataset name (default: the root's folder name).", everyday=True)
    split: str | None = setting(None, "Split to score (default: the dataset's test split).", everyday=True)
    targets: Path | None = setting(None, "Targets JSON (default: test_targets_bop19.json).", everyday=True)
    task: str | None = setting(
        None,
        "localization (AR) | detection (BOP 2024 mAP) (default: what the targets file is for).",
        everyday=True,
    )
    out: Path | None = setting(None, "Folder for scores.json, errors.csv and PNG plots.", everyday=True)
    models_info: Path | None = setting(
        None,
        "Score with this models_info.json instead of the dataset's (e.g. the symmetries that "
        "`posereg symmetries` found).",
        everyday=True,
    )
    per_object: bool = setting(False, "Also print a per-object table.", flag="--per-object", everyday=True)
    metrics: str = setting(
        ",".join(ALL_METRICS), f"Comma-separated subset of {','.join(ALL_METRICS)} (localization task)."
    )
    workers: int = workers("compute the errors (processes)")
    draws: int = setting(
        DRAWS,
        "Bootstrap resamples of the test images for AR's 95 % interval, and for each method's paired "
        "difference from the first (0: none).",
    )
    seed: int = setting(0, "Seed of the bootstrap resamples.", everyday=True)
    sensor: str | None = setting(
        None,
        "BOP 2024 per-sensor layouts: read scene_camera_NAME, depth_NAME/ ... (default: the dataset's "
        "evaluation sensor; '' for the classic names).",
    )


@app.command("evaluate", cls=SettingsCommand)
@with_settings(EvaluateSettings, "evaluate")
def evaluate_cmd(
    settings: EvaluateSettings,
    results: list[Path] = typer.Argument(
        ..., help="BOP results CSV(s): scene_id,im_id,obj_id,score,R,t,time."
    ),
    config_file: Path | None = None,
) -> int:
    """Score pose estimates with the BOP 2019 protocol (headless VSD) and the paper's extras, or a 6D
    detection task with the BOP 2024 mAP."""
    from posereg.bop.dataset import BopDataset
    from posereg.metrics.evaluate import evaluate
    from posereg.metrics.plots import plot_per_object, plot_recall_curves
    from posereg.metrics.report import object_table, summary_table, write_errors_csv, write_scores_json

    s = settings
    root, models_info, dataset, split, targets = s.root, s.models_info, s.dataset, s.split, s.targets
    out, workers, per_object, draws, seed, task, sensor = (
        s.out,
        s.workers,
        s.per_object,
        s.draws,
        s.seed,
        s.task,
        s.sensor,
    )
    check_seed(seed)
    if root is None:
        raise PoseregError("give the dataset with --root BOP_ROOT")
    names = _parse_metrics(s.metrics)
    if workers < 0:
        raise PoseregError(f"--workers must be ≥ 0, got {workers}")
    lo, hi = DRAWS_RANGE
    if draws != 0 and not lo <= draws <= hi:
        raise PoseregError(f"--draws must be 0 (no interval) or in {lo}..{hi}, got {draws}")
    written = ("scores.json", "errors.csv", "*.png", "*/scores.json", "*/errors.csv")
    outputs.check(
        [
            *(("RESULTS", r) for r in results),
            ("--root", root),
            ("--models-info", models_info),
            ("--targets", targets),
            ("--config", config_file),
        ],
        [outputs.folder("--out", out, written)],
    )
    if out is not None:
        check_output_dir(out, "--out")
    for path in results:  # every input readable before the first is scored
        read_text(path)
    ds = BopDataset(root, dataset, models_info, sensor=sensor)
    console.print(ds.preset_note(split), highlight=False, soft_wrap=True)
    if ds.task(split, targets, task) == "detection":
        if tuple(names) != ALL_METRICS:  # the task defines its metrics: a subset would score something else
            raise PoseregError(
                "--metrics applies to the localization task; the 6D detection task's mAPs are always "
                "MSSD and MSPD (BOP 2024)"
            )
        _evaluate_detection(results, ds, split, targets, workers, draws, seed, out, per_object)
        return 0
    all_scores: list[Scores] = []
    for path in results:
        with progress_bar(f"[bold]{path.name}[/]", console=err_console, transient=True) as bar:
            task = bar.add_task("images", total=None)
            s = evaluate(
                path,
                ds,
                split,
                targets,
                names,
                workers,
                progress=lambda done, total, task=task: bar.update(task, completed=done, total=total),
            )
        for w in s.warnings:
            err_console.print(f"[yellow]warning:[/] {w}", highlight=False, soft_wrap=True)
        all_scores.append(s)
    all_scores = _unique_names(all_scores, results)

    _print_wide(summary_table(all_scores))
    first = all_scores[0]
    for m, why in first.skipped.items():
        if m == "vsd" or m == "ar":
            console.print(f"[yellow]{why}[/]", highlight=False, soft_wrap=True)
    if per_object:
        for s in all_scores:
            _print_wide(object_table(s))
    from posereg.export import recorded_colour

    for s, path in zip(all_scores, results, strict=True):
        colour = {True: "RGB-D (colour matched)", False: "depth only", None: "colour not recorded"}
        console.print(
            f"{s.method}: {s.n_targets} targets, {s.n_evaluated} of {s.n_estimates} estimates scored, "
            f"{s.seconds:.1f} s ({s.instances_per_second:.1f} instances/s), {colour[recorded_colour(path)]}",
            highlight=False,
        )

    intervals = _intervals(all_scores, draws, seed) if draws else {}
    if out is not None:
        folders = [label.replace("/", "-").replace("#", "-") for label in labels(results)]
        for s, folder in zip(all_scores, folders, strict=True):
            d = out if len(all_scores) == 1 else out / folder
            write_scores_json(d / "scores.json", s, intervals.get(s.method))
            write_errors_csv(d / "errors.csv", s)
            plot_per_object(s, d)
        plot_recall_curves(all_scores, out)
        console.print(f"wrote scores.json, errors.csv and plots to {out}", highlight=False)
    return 0


def _evaluate_detection(
    results: list[Path],
    ds: BopDataset,
    split: str | None,
    targets: Path | None,
    workers: int,
    draws: int,
    seed: int,
    out: Path | None,
    per_object: bool,
) -> None:
    """``evaluate`` on a 6D detection task: the toolkit's mAPs per results file, printed and written to
    scores.json, with every scored estimate's errors in errors.csv (one folder per file when there are
    several)."""
    from posereg.export import recorded_run
    from posereg.fsutil import write_json
    from posereg.metrics.detection_eval import detection_scores
    from posereg.metrics.detection_report import (
        detection_dict,
        detection_object_table,
        detection_table,
        write_detection_errors_csv,
    )

    split = split or ds.preset.test_split
    names = method_names([p.stem.split("_")[0] for p in results], results)
    rows = []
    for path, name in zip(results, names, strict=True):
        ev = detection_scores(path, ds, split, targets, draws=draws, seed=seed, workers=workers)
        rows.append((name, ev))
        detector = recorded_run(path).get("detector")
        console.print(
            f"{name}: {ev.n_estimates} estimates read, {ev.n_kept} within their image's top, "
            f"{ev.n_scored} scored, {len(ev.map.images)} images"
            + (f"; detector: {detector}" if detector else ""),
            highlight=False,
            soft_wrap=True,
        )
    _print_wide(detection_table(rows, f"{ds.name} / {split} — 6D detection"))
    if per_object:
        for name, ev in rows:
            _print_wide(detection_object_table(name, ev))
    differences = _map_differences(rows, draws, seed) if draws else {}
    if out is not None:
        folders = [label.replace("/", "-").replace("#", "-") for label in labels(results)]
        for (name, ev), folder, path in zip(rows, folders, results, strict=True):
            d = out if len(rows) == 1 else out / folder
            found = detection_dict(name, ev, ds.name, split, recorded_run(path), differences.get(name))
            write_json(d / "scores.json", found)
            write_detection_errors_csv(d / "errors.csv", ev)
        console.print(f"wrote scores.json and errors.csv to {out}", highlight=False)


def _map_differences(rows: list, draws: int, seed: int) -> dict[str, dict[str, Interval]]:
    """Print bop24_mAP's interval per method and each method's paired difference from the first; return
    the differences by method for scores.json."""
    from posereg.metrics.detection import map_difference

    (first_name, first), out = rows[0], {}
    n = len(first.map.images)
    console.print(f"bop24_mAP, 95 % interval over {draws} resamples of the {n} test images:", highlight=False)
    for name, ev in rows:
        line = f"  {name}: {ev.map.intervals['bop24_mAP']}"
        if ev is not first:
            try:
                d = map_difference(ev.map, first.map, draws=draws, seed=seed)
            except PoseregError as e:
                line += f"  (no paired difference: {e})"
            else:
                out[name] = {f"bop24_mAP_minus_{first_name}": d}
                line += f"  − {first_name}: {d.signed()} ({d.verdict}, paired)"
        console.print(line, highlight=False, soft_wrap=True)
    return out
