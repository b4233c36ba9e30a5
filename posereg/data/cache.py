"""The sample cache that ``posereg prepare`` writes and ``train`` / ``register`` read.

Format (a folder, lengths in mm):

- ``samples.npz``: ``target`` (S, N, 3) float32 camera-frame target clouds; ``R_gt`` (S, 3, 3) and
  ``t_gt`` (S, 3) float32 model→camera GT poses; ``obj_id``, ``scene_id``, ``im_id``, ``gt_index`` (S,)
  int64; ``diameter`` and ``visib_fract`` (S,) float32; and, per object, ``source_pool_<obj_id>`` (P, 3)
  float32 voxelised model-surface samples from which a source cloud of M points is drawn.
- ``meta.json``: dataset, split, cloud parameters, counts, and ``"complete": true``. It is written
  last (atomically), so a cache whose writer was killed never reads as valid.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.errors import input_error
from posereg.fsutil import atomic_write, write_json

FORMAT_VERSION = 1
_ARRAYS = ("target", "R_gt", "t_gt", "obj_id", "scene_id", "im_id", "gt_index", "diameter", "visib_fract")


@dataclass
class PairCache:
    """(source pool, target, GT pose) samples of one dataset split."""

    target: np.ndarray  # (S, N, 3) float32, mm
    R_gt: np.ndarray  # (S, 3, 3) float32
    t_gt: np.ndarray  # (S, 3) float32, mm
    obj_id: np.ndarray  # (S,) int64
    scene_id: np.ndarray  # (S,) int64
    im_id: np.ndarray  # (S,) int64
    gt_index: np.ndarray  # (S,) int64
    diameter: np.ndarray  # (S,) float32, mm
    visib_fract: np.ndarray  # (S,) float32
    source_pools: dict[int, np.ndarray]  # obj_id → (P, 3) float32, mm, model frame
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.target)

    @property
    def n_target(self) -> int:
        return int(self.target.shape[1])

    def source(self, obj_id: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw a source cloud (n, 3) for ``obj_id`` (with replacement only when the pool is short)."""
        pool = self.source_pools[int(obj_id)]
        return pool[rng.choice(len(pool), n, replace=len(pool) < n)]

    def subset(self, idx: np.ndarray) -> PairCache:
        """The samples at ``idx`` (e.g. a held-out validation split)."""
        arrays = {k: getattr(self, k)[idx] for k in _ARRAYS}
        return PairCache(**arrays, source_pools=self.source_pools, meta=dict(self.meta))


def save_cache(path: str | Path, cache: PairCache) -> None:
    """Write ``cache`` to folder ``path``; meta.json (with complete=true) goes last."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta_path = path / "meta.json"
    if meta_path.exists():
        meta_path.unlink()  # invalidate first: a crash below must not leave old meta over new arrays
    arrays = {k: getattr(cache, k) for k in _ARRAYS}
    arrays.update({f"source_pool_{o}": p for o, p in cache.source_pools.items()})
    with atomic_write(path / "samples.npz", "wb") as f:
        np.savez(f, **arrays)
    meta = {
        **cache.meta,
        "format_version": FORMAT_VERSION,
        "n_samples": len(cache),
        "n_target": cache.n_target,
        "obj_ids": sorted(int(o) for o in cache.source_pools),
        "complete": True,
    }
    write_json(meta_path, meta)


def load_cache(path: str | Path) -> PairCache:
    """Read a cache folder; refuses missing, incomplete, corrupt or empty caches with a one-line error."""
    path = Path(path)
    meta_path = path / "meta.json"
    if not path.is_dir():
        raise input_error(path, "cache folder not found")
    if not meta_path.is_file():
        raise input_error(path, "not a posereg cache (no meta.json; was `posereg prepare` interrupted?)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except ValueError as e:
        raise input_error(meta_path, f"invalid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise input_error(meta_path, "not a posereg cache meta (expected a JSON object)")
    if not meta.get("complete"):
        raise input_error(
            path, "cache is incomplete (its writer was interrupted); run `posereg prepare` again"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise input_error(
            path, f"cache format {meta.get('format_version')} is not {FORMAT_VERSION}; re-run prepare"
        )
    try:
        with np.load(path / "samples.npz") as z:
            arrays = {k: z[k] for k in _ARRAYS}
            pools = {int(k.rsplit("_", 1)[1]): z[k] for k in z.files if k.startswith("source_pool_")}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise input_error(path / "samples.npz", f"corrupt cache ({type(e).__name__}: {e})") from None
    n = len(arrays["target"])
    if n == 0:
        raise input_error(path, "cache holds no samples")
    if any(len(a) != n for a in arrays.values()):
        raise input_error(path / "samples.npz", "arrays of different lengths")
    missing = set(np.unique(arrays["obj_id"]).tolist()) - set(pools)
    if missing:
        raise input_error(path / "samples.npz", f"no source pool for objects {sorted(missing)}")
    named = {**arrays, **{f"source_pool_{o}": p for o, p in pools.items()}}
    for k, a in named.items():  # a NaN point would train on NaN losses (or crash a kernel) far from here
        bad = ~np.isfinite(a).all(axis=tuple(range(1, a.ndim))) if a.dtype.kind == "f" else None
        if bad is not None and bad.any():
            raise input_error(
                path / "samples.npz",
                f"{k} holds non-finite numbers ({int(bad.sum())} of {len(a)} rows, first "
                f"{int(np.argmax(bad))}); re-run `posereg prepare`",
            )
    return PairCache(**arrays, source_pools=pools, meta=meta)
