"""The object meshes the generator places: procedural ones or a BOP ``models/`` folder's, in mm, each with
its models_info entry and, where it has one, its colour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from posereg.bop import io
from posereg.bop.models import read_model
from posereg.bop.types import ObjectModel
from posereg.errors import input_error
from posereg.geometry.transforms import diameter_of
from posereg.synth.objects import procedural_objects, symmetric_objects


def models_info_entry(vertices: np.ndarray) -> dict:
    """BOP's models_info entry of a mesh (V, 3) mm: diameter, min_*, size_* (rounded to 1e-6 mm)."""
    lo, hi = vertices.min(0), vertices.max(0)
    e = {"diameter": round(diameter_of(vertices), 6)}
    for i, a in enumerate("xyz"):
        e[f"min_{a}"] = round(float(lo[i]), 6)
    for i, a in enumerate("xyz"):
        e[f"size_{a}"] = round(float(hi[i] - lo[i]), 6)
    return e


def make_models(
    n: int, rng: np.random.Generator, symmetric: bool = False, first_id: int = 1
) -> list[ObjectModel]:
    """``n`` procedural asymmetric objects (ids first_id…) with their models_info entries; ``symmetric``:
    shape-symmetric boxes and cans instead (:func:`~posereg.synth.objects.symmetric_objects`)."""
    out = []
    for i, (_, mesh) in enumerate((symmetric_objects if symmetric else procedural_objects)(n, rng)):
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        info = models_info_entry(V)
        out.append(ObjectModel(first_id + i, V, F, info["diameter"], info=info))
    return out


def _model_files(d: Path) -> dict[int, Path]:
    files = {}
    for p in sorted(d.glob("obj_*.ply")):
        try:
            files[int(p.stem[4:])] = p
        except ValueError:
            continue
    return files


def load_models(models_dir: str | Path) -> list[ObjectModel]:
    """Models of a BOP ``models/`` folder with their models_info entries (computed if absent) and their
    colour (:func:`posereg.bop.models.read_model`: vertex colours or a texture; None where a file has
    neither)."""
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise input_error(models_dir, "models folder not found")
    files = _model_files(models_dir)
    if not files:
        raise input_error(models_dir, "no obj_NNNNNN.ply models in this folder")
    info_path = models_dir / "models_info.json"
    raw = io.load_json(info_path) if info_path.is_file() else None
    parsed = io.read_models_info(info_path) if raw is not None else {}
    models = []
    for obj_id, p in files.items():
        m = read_model(p, obj_id, parsed.get(obj_id))
        info = raw.get(str(obj_id)) if raw is not None else None
        info = info or models_info_entry(m.vertices)
        models.append(
            ObjectModel(obj_id, m.vertices, m.faces, float(info["diameter"]), colour=m.colour, info=info)
        )
    return models
