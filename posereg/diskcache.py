"""Per-model preparation kept on disk, so a second ``register`` call on the same model skips it.

Entries are ``.npz`` files named by a hash of (kind, the model's mesh content, the preparation's
parameters) in the cache folder: ``$POSEREG_CACHE_DIR``, else ``$XDG_CACHE_HOME/posereg``, else
``~/.cache/posereg``. Writes go to a temporary file and are renamed into place, so concurrent runs never
read a half-written entry (the last writer wins with identical content). An unreadable entry is rebuilt.
``POSEREG_CACHE_DIR=off`` disables the cache.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path

import numpy as np

from posereg.fsutil import atomic_write

ENV = "POSEREG_CACHE_DIR"
VERSION = 1  # bump when the layout of an entry changes


def cache_folder() -> Path | None:
    """The cache folder in use, or None when disabled."""
    env = os.environ.get(ENV)
    if env is not None:
        return None if env.lower() in ("", "off", "none", "0") else Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "posereg"


def use(folder: Path | str | None) -> None:
    """Use ``folder`` for this process (``--cache-dir``); None keeps the default."""
    if folder is not None:
        os.environ[ENV] = str(folder)


def mesh_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Content hash of a mesh (vertices in mm and faces), independent of its file name or obj_id."""
    h = hashlib.sha256()
    for a in (np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)):
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _path(folder: Path, kind: str, mesh: str, params: tuple) -> Path:
    key = hashlib.sha256(repr((VERSION, kind, mesh, params)).encode()).hexdigest()[:32]
    return folder / f"{kind}-{key}.npz"


def load(kind: str, mesh: str, params: tuple) -> dict[str, np.ndarray] | None:
    """The arrays stored for (kind, mesh, params), or None (absent, disabled or unreadable)."""
    folder = cache_folder()
    if folder is None:
        return None
    path = _path(folder, kind, mesh, params)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def save(kind: str, mesh: str, params: tuple, arrays: dict[str, np.ndarray]) -> None:
    """Store arrays for (kind, mesh, params); a cache that cannot be written is skipped silently."""
    folder = cache_folder()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_write(_path(folder, kind, mesh, params), "wb") as f:
            np.savez(f, **arrays)
    except OSError:
        return
