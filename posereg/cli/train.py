"""``posereg train``: train a network on a prepare cache, a BOP root, or pairs rendered on the fly.

    posereg train --data CACHE|BOP_ROOT --model dcp-mn --preset tiny|cpu|paper --out RUN_DIR [options]
    posereg train --render MODELS|BOP_ROOT [--render ...] [--procedural N] --preset long --out RUN_DIR

Writes RUN_DIR/{last.pt, best.pt, metrics.jsonl, metrics.csv, config.json, summary.json} (and
RUN_DIR/snapshots/ with ``--snapshot-every``); a BOP root is
first turned into RUN_DIR/cache with :func:`posereg.data.prepare.build_cache` (reused on ``--resume``).
Multi-GPU: ``torchrun --nproc_per_node G -m posereg train ...`` (only rank 0 writes and prints).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, check_seed, console, progress_bar
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import input_error
from posereg.fsutil import write_json
from posereg.settings import to_dict
from posereg.training.settings import TrainSettings

if TYPE_CHECKING:
    from posereg.data.cache import PairCache
    from posereg.data.rendered import OnlineData


def _load_data(data: Path, out: Path, split: str | None, n_target: int, seed: int, workers: int) -> PairCache:
    """A cache folder is read; a BOP root (has models/) is prepared into OUT/cache once."""
    from posereg.data.cache import load_cache

    if (data / "meta.json").is_file() or (data / "samples.npz").exists():
        return load_cache(data)
    if not data.is_dir():
        raise input_error(data, "not found (expected a cache folder from `posereg prepare` or a BOP root)")
    if not (data / "models").is_dir():
        raise input_error(data, "neither a posereg cache (meta.json) nor a BOP root (models/)")
    cache_dir = out / "cache"
    if (cache_dir / "meta.json").is_file():
        return load_cache(cache_dir)
    from posereg.bop.dataset import BopDataset
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache
    from posereg.geometry.clouds import CloudParams

    ds = BopDataset(data)
    split = split or ds.preset.train_splits[0]
    with console.status(f"preparing {ds.name}/{split} into {cache_dir}"):
        cache, report = build_cache(
            ds, split, params=CloudParams(n_target=max(n_target, 1)), seed=seed, workers=workers
        )
    if len(cache) == 0:
        raise input_error(
            data, f"split {split!r} gave no usable training samples ({report.skipped_by_reason})"
        )
    save_cache(cache_dir, cache)
    return cache


def _online(render: list[Path], procedural: int, symmetries: list[Path]) -> OnlineData:
    """Models folders (obj_*.ply) or BOP roots (their models/) to render pairs of, plus procedural objects.

    symmetries: models_info.json files (e.g. from ``posereg symmetries``), one per --render in order, whose
    symmetry annotations replace the folder's own. Any annotated symmetry turns on symmetry-aware GT."""
    from dataclasses import replace

    from posereg.bop.io import read_models_info
    from posereg.data.rendered import SYMMETRY_CANDIDATES, OnlineData, RenderSpec
    from posereg.synth.writer import load_models

    if symmetries and len(symmetries) != len(render):
        raise input_error(None, f"give one --symmetries per --render ({len(symmetries)} for {len(render)})")
    models, sources = [], []
    for i, r in enumerate(render):
        folder = r / "models" if (r / "models").is_dir() else r
        if not folder.is_dir():
            raise input_error(r, "not found (expected a models folder with obj_NNNNNN.ply or a BOP root)")
        loaded = load_models(folder)
        if symmetries:
            info = read_models_info(symmetries[i])
            keys = ("symmetries_discrete", "symmetries_continuous")
            loaded = [
                replace(m, info={**m.info, **{k: info.get(m.obj_id, {}).get(k, []) for k in keys}})
                for m in loaded
            ]
            sources.append(f"{folder} (symmetries: {symmetries[i]})")
        else:
            sources.append(str(folder))
        models += loaded
    annotated = any(m.info.get("symmetries_discrete") or m.info.get("symmetries_continuous") for m in models)
    if procedural < 0:
        raise input_error(None, f"--procedural must be ≥ 0, got {procedural}")
    if procedural == 0 and not models:
        raise input_error(None, "--procedural 0 needs at least one --render models folder")
    spec = RenderSpec(n_procedural=procedural, symmetry_candidates=SYMMETRY_CANDIDATES if annotated else 0)
    return OnlineData(models, spec, sources)


def _check_data(check: Path, out: Path, n_target: int, seed: int) -> PairCache:
    """A cache folder as it is; a BOP root's test split (or its first) prepared once into OUT/check."""
    from posereg.data.cache import load_cache

    if (check / "meta.json").is_file():
        return load_cache(check)
    cache_dir = out / "check"
    if (cache_dir / "meta.json").is_file():
        return load_cache(cache_dir)
    if not (check / "models").is_dir():
        raise input_error(check, "neither a posereg cache (meta.json) nor a BOP root (models/)")
    from posereg.bop.dataset import BopDataset
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache
    from posereg.geometry.clouds import CloudParams

    ds = BopDataset(check)
    splits = [p.name for p in sorted(check.iterdir()) if p.is_dir() and p.name != "models"]
    split = next((s for s in ("test", *ds.preset.train_splits) if s in splits), None)
    if split is None:
        raise input_error(check, "no test or training split to check on")
    with console.status(f"preparing the check set {ds.name}/{split} into {cache_dir}"):
        cache, _ = build_cache(ds, split, params=CloudParams(n_target=max(n_target, 1)), seed=seed)
    if len(cache) == 0:
        raise input_error(check, f"split {split!r} gave no usable instances to check on")
    save_cache(cache_dir, cache)
    return cache


@app.command(cls=SettingsCommand)
@with_settings(TrainSettings, "train")
def train(settings: TrainSettings, config_file: Path | None = None) -> None:
    """Train DCP-MN (or an ablation) with Adam; best.pt by held-out rotation accuracy."""
    from posereg.training import make_config
    from posereg.training import train as run_training

    s = settings
    data, render, procedural, online, symmetries, check = (
        s.data,
        s.render,
        s.procedural,
        s.online,
        s.symmetries,
        s.check,
    )
    out, seed, resume, overwrite, init, workers = s.out, s.seed, s.resume, s.overwrite, s.init, s.workers
    check_seed(seed)
    if out is None:
        raise input_error(None, "give the run folder with --out RUN_DIR")
    if workers < 0:
        raise input_error(None, f"--workers must be ≥ 0, got {workers}")
    if s.max_minutes is not None and not s.max_minutes > 0:  # 0 is not "no limit": leave the option out
        raise input_error(None, f"--max-minutes must be > 0, got {s.max_minutes}")
    if s.snapshot_every < 0:
        raise input_error(None, f"--snapshot-every must be ≥ 0, got {s.snapshot_every}")
    config = make_config(s)  # the settings are a Recipe
    main_rank = int(os.environ.get("RANK", "0")) == 0
    if (data is not None) == bool(render or online):
        raise input_error(
            None, "give either --data (a cache or BOP root) or --render/--online (pairs rendered)"
        )
    if symmetries and not render:
        raise input_error(None, "--symmetries goes with --render")
    if procedural is not None and not render:
        raise input_error(None, "--procedural goes with --render")
    if main_rank:  # before any data is read: never over an input, never over a previous run unasked
        from posereg.training.run_dir import CLEARED, RUN_FILES, begin, check_writable, previous_run

        reads = [("--data", data), ("--check", check), ("--init", init), ("--config", config_file)]
        reads += [("--render", r) for r in render or []] + [("--symmetries", s) for s in symmetries or []]
        writes = (*RUN_FILES, "snapshots/*", "cache/*", "check/*", ".lock", outputs.MARKER)
        cleared = CLEARED if overwrite and not resume and previous_run(out) else ()  # begin: not both
        outputs.check(reads, [outputs.folder("--out", out, writes, cleared)])
        begin(out, resume, overwrite)
    if data is not None:
        source: PairCache | OnlineData = _load_data(data, out, s.split, config.model.n_target, seed, workers)
    else:
        source = _online(render or [], 1024 if procedural is None else procedural, symmetries or [])
    check_cache = _check_data(check, out, config.model.n_target, seed) if check is not None else None
    if main_rank:  # the data is there: the run starts, with what it was told
        check_writable(out)
        write_json(out / "settings.json", to_dict(settings))
    progress = progress_bar("[bold]train[/]", info=True, remaining=True, disable=not main_rank)
    with progress:
        task = progress.add_task("train", total=config.iterations, info="")

        def on_step(d: dict) -> None:
            info = f"loss {d['loss']:.3f}" if d["loss"] is not None else "loss skipped"
            if d["skipped"]:
                info += f" | skipped {d['skipped']}"
            if d["val"]:
                v = d["val"]
                info += f" | val recall {v.get('val_inlier_recall', 0.0):.2f}"
                info += f" rot {v['val_rot_median']:.1f}° ok@10° {v['val_acc10']:.2f}"
                if "check_rot_median" in v:
                    info += f" | check rot {v['check_rot_median']:.1f}° ok@10° {v['check_acc10']:.2f}"
            progress.update(task, completed=d["step"], info=info)

        result = run_training(
            source,
            config,
            out,
            device=s.device,
            resume=resume,
            init=init,
            workers=workers,
            max_seconds=None if s.max_minutes is None else s.max_minutes * 60,
            callback=on_step,
            check=check_cache,
            snapshot_every=s.snapshot_every,
        )
    if not main_rank:
        return
    table = Table(title=f"posereg train — {out}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row("steps", str(result.step))
    table.add_row("skipped (non-finite) steps", str(result.skipped_steps))
    table.add_row("throughput", f"{result.samples_per_s:.1f} samples/s")
    table.add_row("waiting on data", f"{result.data_wait_fraction:.1%} of the training time")
    if result.best:
        b = result.best
        table.add_row("best step", str(b["step"]))
        table.add_row("best val rotation < 10°", f"{b['val_acc10']:.1%}")
        table.add_row("best val median rotation error", f"{b['val_rot_median']:.1f}°")
        table.add_row("best val matches / true", f"{b['val_matches']:.1f} / {b['val_true_matches']:.1f}")
    console.print(table)
