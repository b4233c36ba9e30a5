"""The benchmark's inputs: the synthetic training set and its cache, the cluttered split, the test sets.

Each built input has a manifest beside it (``NAME.inputs.json``: the seed, the mode's sizes and the version of
the code that makes it); an input built for another manifest, or by a bench that wrote none, is removed and
built again, so a rerun never reuses a dataset of another seed, mode or generator.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from bench.modes import LMO, ROOT, YCBV, Mode, log
from posereg.bop import BopDataset
from posereg.bop.io import read_models_info
from posereg.fsutil import write_json

# --- data ----------------------------------------------------------------------------------------


def code_version(*parts: str) -> str:
    """A hash of the Python sources of ``posereg/PART`` (a subpackage or a file) for each part."""
    h = hashlib.sha256()
    for part in parts:
        path = ROOT / "posereg" / part
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(f.relative_to(ROOT).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def reuse(out: Path, done: Path, manifest: dict) -> bool:
    """True when ``out`` was built for ``manifest`` and is finished (``done`` exists). Otherwise ``out`` is
    removed when it was built for another manifest (or one not recorded), ``manifest`` is recorded, and the
    caller builds (an unfinished build for the same manifest is left to resume)."""
    record = out.with_name(f"{out.name}.inputs.json")
    try:
        have = json.loads(record.read_text())
    except (OSError, ValueError):
        have = None
    if have == manifest:
        return done.exists()
    if out.is_dir() and not out.is_symlink():
        shutil.rmtree(out)
    elif out.exists() or out.is_symlink():
        out.unlink()
    else:
        have = "absent"
    if have != "absent":
        log(f"  {out.name} was built for {have or 'an unrecorded run'}: building it again for {manifest}")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(record, manifest)
    return False


def _manifest(seed: int, code: tuple[str, ...], **sizes) -> dict:
    return {"seed": seed, **sizes, "code": code_version(*code)}


SYNTH_CODE = ("synth", "geometry", "bop")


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
    real = LMO.is_dir() and YCBV.is_dir()
    sizes = {"train": [mode.train_scenes, mode.train_images], "test": [1, mode.test_images]}  # scenes, images
    manifest = _manifest(seed, SYNTH_CODE, mode=mode.name, **sizes, objects="real" if real else "procedural")
    if reuse(out, out / "test_targets_bop19.json", manifest):
        return out
    models = merged_models(work / "models_all") if real else None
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
    images = 120 if mode.name in ("full", "eval") else 12
    visibility = list(CLUTTER_VISIBILITY)
    manifest = _manifest(
        seed, SYNTH_CODE, images=images, objects=list(CLUTTER_OBJECTS), visibility=visibility
    )
    if reuse(out, out / "test_targets_bop19.json", manifest):
        return out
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
    if not (YCBV / "models").is_dir():
        return None
    if reuse(out, out, _manifest(0, ("geometry",))):
        return out
    log("finding the YCB-V models' symmetries (posereg symmetries)")
    write_json(out, models_info_with_symmetries(load_models(YCBV / "models")))
    return out


def make_cache(work: Path, synth: Path, seed: int) -> Path:
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache

    out = work / "cache-train"
    synth_manifest = json.loads(synth.with_name(f"{synth.name}.inputs.json").read_text())
    if reuse(out, out / "meta.json", _manifest(seed, ("data", "geometry", "bop"), synth=synth_manifest)):
        return out
    log("preparing the training cache")
    cache, report = build_cache(BopDataset(synth, "synth"), "train", seed=seed, workers=0)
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
