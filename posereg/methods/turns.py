"""The turns of a model that its depth may not tell apart: the poses a colour term gets to choose from.

A box fits its own depth after a 180° turn about any of its principal axes, a can after any turn about its
axis. The verification (methods/refine.py) ranks candidates it was handed; with colour it also ranks these
turns of its best picks, so the print can choose. The turns: the 180° turns about the principal axes of the
model's surface samples (through their centroid), the discrete symmetries :func:`find_symmetries` finds in
the mesh (a square prism's quarter turns), and turns about each continuous axis it finds (annotated ones
too) in ``axis_step_deg`` steps. Found symmetries are kept on disk per mesh (:mod:`posereg.diskcache`).
"""

from __future__ import annotations

import numpy as np

from posereg import diskcache
from posereg.bop.types import ObjectModel
from posereg.geometry.transforms import axis_angle

_SPEC = ("find_symmetries", 0.02, 3000, 0)  # tolerance, samples, seed of the search: the cache key


def about(axis: np.ndarray, point: np.ndarray, rad: float) -> np.ndarray:
    """The model-frame rigid motion (4, 4) turning by ``rad`` about ``axis`` (3,) through ``point`` (3,)."""
    S = np.eye(4)
    S[:3, :3] = axis_angle(np.asarray(axis, np.float64), float(rad))
    S[:3, 3] = np.asarray(point, np.float64) - S[:3, :3] @ np.asarray(point, np.float64)
    return S


ARRAYS: dict[str, diskcache.Shape] = {"continuous": (None, 6), "discrete": (None, 4, 4)}  # a disk entry


def found_symmetries(model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """Continuous axes (C, 6) [axis, point] and discrete symmetries (D, 4, 4) of the mesh, as
    :func:`~posereg.geometry.symmetry.find_symmetries` finds them (once per mesh; kept on disk)."""
    mesh = diskcache.mesh_hash(model.vertices, model.faces)
    stored = diskcache.load("symmetries", mesh, _SPEC, ARRAYS)
    if stored is not None:
        return stored["continuous"].reshape(-1, 6), stored["discrete"].reshape(-1, 4, 4)
    from posereg.geometry.symmetry import find_symmetries

    found = find_symmetries(model.vertices, model.faces, _SPEC[1], _SPEC[2], _SPEC[3])
    cont = np.array([[*c["axis"], *c["offset"]] for c in found.continuous], np.float64).reshape(-1, 6)
    disc = np.array(found.discrete, np.float64).reshape(-1, 4, 4)
    diskcache.save("symmetries", mesh, _SPEC, {"continuous": cont, "discrete": disc})
    return cont, disc


def continuous_axes(model: ObjectModel) -> np.ndarray:
    """(C, 6) [unit axis, point on it] (model frame, mm): the continuous symmetries annotated and found."""
    annotated = [[*c["axis"], *c.get("offset", (0.0, 0.0, 0.0))] for c in model.symmetries_continuous]
    axes = np.concatenate([np.array(annotated, np.float64).reshape(-1, 6), found_symmetries(model)[0]])
    axes[:, :3] /= np.maximum(np.linalg.norm(axes[:, :3], axis=1, keepdims=True), 1e-12)
    return axes


def model_turns(model: ObjectModel, samples: np.ndarray, axis_step_deg: float) -> np.ndarray:
    """Model-frame rigid motions (K, 4, 4) that depth may not tell from the identity (see the module
    docstring); ``samples`` (S, 3): the model's surface samples (their principal axes and centroid)."""
    c = samples.mean(0)  # (3,)
    _, axes = np.linalg.eigh(np.cov((samples - c).T))  # (3, 3) columns: principal axes
    turns = [about(a, c, np.pi) for a in axes.T]
    turns += list(found_symmetries(model)[1])
    turns += [np.asarray(S, np.float64) for S in model.symmetries_discrete]
    steps = np.arange(axis_step_deg, 360.0 - 1e-9, axis_step_deg)  # (n,) degrees, the identity left out
    for row in continuous_axes(model):
        turns += [about(row[:3], row[3:], np.radians(d)) for d in steps]
    return np.array(turns, np.float64).reshape(-1, 4, 4)
