"""Object models (docs/DESIGN.md §6): the mesh read in mm with its colours (vertex colours or a texture),
checked against its models_info entry, and the units of a user's mesh. Each reader names the file and the
problem."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from posereg.bop.io import read_models_info
from posereg.bop.types import ObjectModel
from posereg.errors import input_error
from posereg.fsutil import atomic_write
from posereg.units import MM_PER


def read_model(path: str | Path, obj_id: int, info: dict | None = None) -> ObjectModel:
    """Read a mesh (mm) with trimesh: PLY (with vertex colours or a texture), OBJ + MTL, …; ``info`` is its
    models_info entry (diameter, symmetries). Its colour, if any, rides along as ``ObjectModel.colour``."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise input_error(path, "model file not found")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types on corrupt files
        raise input_error(path, f"cannot read mesh ({type(e).__name__}: {e})") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(faces) == 0 or len(vertices) < 3:
        raise input_error(path, "not a triangle mesh (no faces)")
    if not np.all(np.isfinite(vertices)):
        raise input_error(path, "mesh has non-finite vertices")
    _check_faces(path, faces, len(vertices))
    from posereg.geometry.transforms import diameter_of

    if not np.ptp(vertices, axis=0).max() > 0:
        raise input_error(path, "mesh has zero size (all its vertices coincide)")
    if info is None:
        info = {"diameter": diameter_of(vertices), "symmetries_discrete": [], "symmetries_continuous": []}
    else:
        _check_units(path, diameter_of(vertices), float(info["diameter"]))
    return ObjectModel(
        obj_id=int(obj_id),
        vertices=vertices,
        faces=faces,
        diameter=float(info["diameter"]),
        symmetries_discrete=list(info.get("symmetries_discrete", [])),
        symmetries_continuous=list(info.get("symmetries_continuous", [])),
        path=path,
        colour=_mesh_colour(path, mesh),
    )


def _check_faces(path: Path, faces: np.ndarray, n_vertices: int) -> None:
    """Every face (F, 3) names three vertices of the mesh (a PLY may list an index past its vertices)."""
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise input_error(path, f"faces of shape {faces.shape}, expected triangles (F, 3)")
    bad = np.flatnonzero(((faces < 0) | (faces >= n_vertices)).any(axis=1))
    if len(bad):
        f = int(bad[0])
        raise input_error(
            path,
            f"{len(bad)} face(s) name a vertex the mesh does not have (face {f}: {faces[f].tolist()}, "
            f"vertices 0..{n_vertices - 1})",
        )


def _mesh_colour(path: Path, mesh: Any):
    """The mesh's colour (:func:`posereg.geometry.colour.from_trimesh`); a colour that cannot be read
    (a texture file missing, a broken image) is one line naming the file."""
    from posereg.geometry.colour import from_trimesh

    try:
        return from_trimesh(mesh)
    except Exception as e:  # PIL and trimesh raise many types on broken textures
        raise input_error(path, f"cannot read the mesh's colour ({type(e).__name__}: {e})") from None


# The mesh's own diameter may differ from models_info.json's (another vertex set, rounding), never by
# this factor: a model in metres (or cm) against a diameter in mm is 10× to 1000× off.
UNITS_RATIO_MAX = 2.0
METRES_EXTENT_MM = 5.0  # a mesh whose diameter is below this "mm" is almost surely in metres


def _check_units(path: Path, mesh_mm: float, info_mm: float) -> None:
    ratio = info_mm / max(mesh_mm, 1e-12)
    if not (1.0 / UNITS_RATIO_MAX <= ratio <= UNITS_RATIO_MAX):
        hint = " (the mesh looks like metres; posereg reads mm)" if ratio > 100 else ""
        raise input_error(
            path,
            f"mesh diameter {mesh_mm:.4g} does not match models_info.json's {info_mm:.4g} mm"
            f"{hint}: wrong units?",
        )


def model_units_warning(model: ObjectModel) -> str | None:
    """A warning when a mesh read without models_info.json looks like it is in metres, else None."""
    if model.diameter < METRES_EXTENT_MM:
        return (
            f"{model.path}: the mesh is {model.diameter:.3g} across; posereg reads models in mm, "
            "so this looks like metres (scale it by 1000)"
        )
    return None


def write_model_ply(
    path: str | Path, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None
) -> None:
    """Write a mesh (mm) as binary PLY via trimesh, atomically; ``colours`` (V, 3) uint8 sRGB become
    ``red green blue`` uchar vertex properties, as in the BOP LM / LM-O models (no alpha)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if colours is not None:
        c = np.asarray(colours)
        if c.shape != (len(mesh.vertices), 3) or c.dtype != np.uint8:
            raise ValueError(f"colours must be ({len(mesh.vertices)}, 3) uint8, got {c.shape} {c.dtype}")
        mesh.vertex_attributes.update({"red": c[:, 0], "green": c[:, 1], "blue": c[:, 2]})
    data = mesh.export(file_type="ply")
    with atomic_write(path, "wb") as f:
        f.write(data)


MESH_METRES_BELOW, MESH_MM_FROM = 2.0, 50.0  # a mesh's diameter: < 2 is metres, ≥ 50 mm; between, ask


def resolve_mesh_units(model: ObjectModel, units: str = "auto", fits=None) -> tuple[ObjectModel, str, str]:
    """The model in mm → (it, its units, why). ``units`` mm, cm or m scales it; auto reads the
    models_info.json beside the mesh (its diameter is mm), else the mesh's size d: < 2 is m, ≥ 50 is mm,
    between, the unit whose size ``fits`` (diameter mm → bool: can the masked depth show it), mm first."""
    import dataclasses

    path, d = model.path, model.diameter
    if units != "auto":
        used, how = units, "--mesh-units"
    else:
        used, how = _units_from_info(model)
        if used is None:
            if d < MESH_METRES_BELOW:
                used, how = "m", f"{how}the mesh is {d:.3g} across: metres"
            elif d >= MESH_MM_FROM:
                used, how = "mm", f"{how}the mesh is {d:.4g} across: mm"
            else:
                ok = [u for u in ("mm", "cm", "m") if fits is not None and fits(d * MM_PER[u])]
                if not ok:
                    raise input_error(
                        path,
                        f"cannot tell the mesh's units: it is {d:.3g} across (mm, cm or m?) and against the "
                        "masked depth none fits; give --mesh-units mm|cm|m",
                    )
                also = f" ({' and '.join(ok[1:])} too: --mesh-units to choose)" if len(ok) > 1 else ""
                fit = f"only {ok[0]} fits" if len(ok) == 1 else f"{ok[0]}, posereg's own unit, fits{also}"
                used, how = ok[0], f"{how}the mesh is {d:.3g} across; {fit} the masked depth"
    f = MM_PER[used]
    if f == 1.0:
        return model, used, how
    return dataclasses.replace(model, vertices=model.vertices * f, diameter=d * f), used, how


def _units_from_info(model: ObjectModel) -> tuple[str | None, str]:
    """The units a models_info.json beside the mesh implies (its diameter / the mesh's ≈ 1, 10, 1000)."""
    import re

    info_path = model.path.parent / "models_info.json"
    if not info_path.is_file():
        return None, ""
    info = read_models_info(info_path)
    m = re.fullmatch(r"obj_(\d+)", model.path.stem)
    entry = info.get(int(m[1])) if m else None
    if entry is None:
        return None, f"{info_path.name} has no entry for {model.path.name}; "
    ratio = entry["diameter"] / model.diameter
    for u, f in MM_PER.items():
        if 1.0 / UNITS_RATIO_MAX <= ratio / f <= UNITS_RATIO_MAX:
            return u, f"{info_path} (diameter {entry['diameter']:.4g} mm)"
    raise input_error(
        model.path,
        f"cannot tell the mesh's units: it is {model.diameter:.4g} across and {info_path} says "
        f"{entry['diameter']:.4g} mm ({ratio:.3g}×, not 1, 10 or 1000); give --mesh-units mm|cm|m",
    )
