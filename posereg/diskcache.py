"""Per-model preparation kept on disk, so a second ``register`` call on the same model skips it.

Entries are ``.npz`` files named by a hash of (kind, the model's mesh content, the preparation's
parameters) in the cache folder: ``$POSEREG_CACHE_DIR``, else ``$XDG_CACHE_HOME/posereg``, else
``~/.cache/posereg``. Writes go to a temporary file and are renamed into place, so concurrent runs never
read a half-written entry (the last writer wins with identical content). An entry that cannot be read, or
whose arrays are not the ones asked for (names, shapes, finite numbers), is a miss: rebuilt and written over.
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


Shape = tuple[int | str | None, ...]  # per axis: its size, a name all arrays agree on, or None (any)


def load(kind: str, mesh: str, params: tuple, expect: dict[str, Shape]) -> dict[str, np.ndarray] | None:
    """The arrays stored for (kind, mesh, params), or None: absent, disabled, unreadable, or not exactly the
    arrays ``expect`` names with its shapes and finite values (a stale or damaged entry is a miss)."""
    folder = cache_folder()
    if folder is None:
        return None
    path = _path(folder, kind, mesh, params)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    return arrays if _fits(arrays, expect) else None


def _fits(arrays: dict[str, np.ndarray], expect: dict[str, Shape]) -> bool:
    if set(arrays) != set(expect):
        return False
    sizes: dict[str, int] = {}
    for k, shape in expect.items():
        a = arrays[k]
        if a.ndim != len(shape) or a.dtype.kind not in "biuf" or not np.all(np.isfinite(a)):
            return False
        for n, want in zip(a.shape, shape, strict=True):
            if isinstance(want, str):
                want = sizes.setdefault(want, n)
            if want is not None and n != want:
                return False
    return True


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
