"""The benchmark's inputs: the synthetic training set and its cache, the cluttered split, the test sets."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from bench.modes import LMO, YCBV, Mode, log
from posereg.bop import BopDataset
from posereg.bop.io import read_models_info, write_json

# --- data ----------------------------------------------------------------------------------------


def merged_models(out: Path) -> Path:
    """LM-O's and YCB-V's models in one BOP models folder (ids renumbered 1..29; for training only)."""
    dst = out / "models"
    if (dst / "models_info.json").is_file():
        return dst
    tmp = out / "models.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    info: dict[str, dict] = {}
    new_id = 0
    for src in (LMO / "models", YCBV / "models"):
        src_info = json.loads((src / "models_info.json").read_text())
        for obj_id in sorted(int(k) for k in src_info):
            new_id += 1
            shutil.copy(src / f"obj_{obj_id:06d}.ply", tmp / f"obj_{new_id:06d}.ply")
            info[str(new_id)] = src_info[str(obj_id)]
    write_json(tmp / "models_info.json", info)
    read_models_info(tmp / "models_info.json")  # validate
    tmp.rename(dst)
    return dst


def make_synth(work: Path, mode: Mode, seed: int) -> Path:
    """The synthetic dataset every network trains on (and the synthetic test split)."""
    from posereg.synth import generate_dataset

    out = work / "synth"
    if (out / "test_targets_bop19.json").is_file():
        return out
    models = merged_models(work / "models_all") if LMO.is_dir() and YCBV.is_dir() else None
    log(f"generating synthetic dataset ({'real objects' if models else 'procedural objects'}) in {out}")
    generate_dataset(
        out,
        models_dir=models,
        scenes={"train": mode.train_scenes, "test": 1},
        images_per_scene={"train": mode.train_images, "test": mode.test_images},
        seed=seed,
    )
    return out


# the cluttered split of issue 22: YCB-V's bowl, mug, boxes, cans and clamps at rest on the table, 30–70 %
# visible, seen from low down; the test targets are the instances in that visibility range only
CLUTTER_OBJECTS = (2, 3, 4, 6, 13, 14, 19, 20)
CLUTTER_VISIBILITY = (0.3, 0.7)


def make_clutter(work: Path, mode: Mode, seed: int) -> Path | None:
    """The cluttered table-top test split (None without the shared YCB-V models)."""
    from posereg.synth import generate_dataset

    if not YCBV.is_dir():
        return None
    out = work / "clutter"
    if (out / "test_targets_bop19.json").is_file():
        return out
    images = 120 if mode.name in ("full", "eval") else 12
    log(f"generating the cluttered table-top split ({images} images) in {out}")
    generate_dataset(
        out,
        models_dir=YCBV / "models",
        scenes={"train": 0, "test": 1},
        images_per_scene={"train": 1, "test": images},
        seed=seed,
        table_top=True,
        visibility=CLUTTER_VISIBILITY,
        obj_ids=CLUTTER_OBJECTS,
    )
    return out


def ycbv_symmetries(work: Path) -> Path | None:
    """The shared YCB-V models' symmetries as ``posereg symmetries`` finds them (None without the models)."""
    from posereg.geometry.symmetry import models_info_with_symmetries
    from posereg.synth.writer import load_models

    out = work / "ycbv-models_info-symmetries.json"
    if out.is_file() or not (YCBV / "models").is_dir():
        return out if out.is_file() else None
    log("finding the YCB-V models' symmetries (posereg symmetries)")
    write_json(out, models_info_with_symmetries(load_models(YCBV / "models")))
    return out


def make_cache(work: Path, synth: Path, seed: int) -> Path:
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache

    out = work / "cache-train"
    if (out / "meta.json").is_file():
        return out
    log("preparing the training cache")
    cache, report = build_cache(BopDataset(synth, "synth"), "train", seed=seed, workers=1)
    log(f"  kept {report.kept}, skipped {dict(report.skipped_by_reason)}")
    save_cache(out, cache)
    return out


# --- test sets -----------------------------------------------------------------------------------


@dataclass
class TestSet:
    """One table's inputs: a dataset split and the images it uses."""

    name: str
    dataset: BopDataset
    split: str
    all_instances: bool
    images: set[tuple[int, int]] | None = None  # None: every image of the split's targets


def _image_keys(ds: BopDataset, split: str, all_instances: bool) -> list[tuple[int, int]]:
    targets = ds.all_targets(split) if all_instances else ds.targets(split)
    return sorted({(t.scene_id, t.im_id) for t in targets})


def test_sets(work: Path, synth: Path, mode: Mode) -> list[TestSet]:
    sets = []
    if LMO.is_dir():
        sets.append(TestSet("LM-O (real, 1 frame)", BopDataset(LMO, "lmo"), "test", False))
    if YCBV.is_dir():
        ds = BopDataset(YCBV, "ycbv")
        keys = _image_keys(ds, "train_real", True)
        step = max(1, len(keys) // mode.ycbv_images) if mode.ycbv_images else 1
        used = keys[::step][: mode.ycbv_images] if mode.ycbv_images else keys
        sets.append(TestSet("YCB-V (real)", ds, "train_real", True, set(used)))
    ds = BopDataset(synth, "synth")
    sets.append(TestSet("Synthetic (held-out test split)", ds, "test", False))
    clutter = make_clutter(work, mode, 0)
    if clutter is not None:
        sets.append(
            TestSet(
                "Clutter (synthetic YCB-V, table-top, 30–70 % visible)",
                BopDataset(clutter, "synth"),
                "test",
                False,
            )
        )
    return sets
