"""Errors of every evaluated estimate against every GT instance of its object, one image at a time.

This mirrors eval_calc_errors.py of the BOP toolkit, including its shortcuts, which change no recall:
VSD = 1 for every τ when the projected bounding spheres do not overlap, MSSD and ADD(-S) = ∞ when the
two model centres are a diameter or more apart. An image is the unit of work so that ``workers`` processes
can share the split; each process loads the (eval) models it needs once.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posereg.bop.dataset import BopDataset
from posereg.bop.images import read_depth
from posereg.metrics import pose_errors as E
from posereg.metrics.protocol import VSD_TAUS
from posereg.metrics.rendering import ModelRaycaster
from posereg.metrics.symmetry import is_symmetric, model_symmetries
from posereg.metrics.vsd import sphere_projections_overlap, vsd


@dataclass
class GroupPoses:
    """The poses of one target: GT instances of the object and its evaluated estimates."""

    obj_id: int
    R_g: np.ndarray  # (G, 3, 3)
    t_g: np.ndarray  # (G, 3) mm
    R_e: np.ndarray  # (E, 3, 3)
    t_e: np.ndarray  # (E, 3) mm


@dataclass
class ImageJob:
    """Everything needed to compute the errors of one image's targets."""

    scene_id: int
    im_id: int
    K: np.ndarray  # (3, 3)
    width: int
    height: int
    depth_path: Path | None  # None: no VSD
    depth_scale: float
    groups: list[GroupPoses] = field(default_factory=list)


@dataclass
class _Model:
    pts: np.ndarray  # (V, 3) models_eval vertices, mm
    faces: np.ndarray  # (F, 3)
    diameter: float
    syms: np.ndarray  # (S, 4, 4)
    symmetric: bool
    raycaster: ModelRaycaster | None = None


class ModelStore:
    """Eval models of one dataset, loaded on first use (one store per process)."""

    def __init__(self, root: str | Path, name: str | None, models_info: str | None = None):
        self.dataset = BopDataset(root, name, models_info)
        self._models: dict[int, _Model] = {}

    def get(self, obj_id: int) -> _Model:
        m = self._models.get(obj_id)
        if m is None:
            model = self.dataset.model(obj_id, eval=True)
            m = _Model(
                model.vertices, model.faces, model.diameter, model_symmetries(model), is_symmetric(model)
            )
            self._models[obj_id] = m
        return m

    def raycaster(self, obj_id: int) -> ModelRaycaster:
        m = self.get(obj_id)
        if m.raycaster is None:
            m.raycaster = ModelRaycaster(m.pts, m.faces)
        return m.raycaster


def group_errors(
    job: ImageJob,
    g: GroupPoses,
    store: ModelStore,
    metrics: tuple[str, ...],
    delta: float,
    depth: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """Errors of the group's estimates vs its GT instances: name → (E, G), "vsd" → (E, G, T_τ)."""
    m = store.get(g.obj_id)
    n_e, n_g = len(g.R_e), len(g.R_g)
    out: dict[str, np.ndarray] = {}
    want = set(metrics)
    if "rot" in want:
        out["rot"] = np.array(
            [[E.rotation_error(g.R_e[i], g.R_g[j]) for j in range(n_g)] for i in range(n_e)]
        ).reshape(n_e, n_g)
    if "trans" in want:
        out["trans"] = np.array(
            [[E.translation_error(g.t_e[i], g.t_g[j]) for j in range(n_g)] for i in range(n_e)]
        ).reshape(n_e, n_g)
    for name in ("mssd", "mspd", "add"):
        if name in want:
            out[name] = np.full((n_e, n_g), np.inf)
    if "vsd" in want and depth is not None:
        out["vsd"] = np.ones((n_e, n_g, len(VSD_TAUS)))
    for i in range(n_e):
        for j in range(n_g):
            Re, te, Rg, tg = g.R_e[i], g.t_e[i], g.R_g[j], g.t_g[j]
            spheres_overlap = np.linalg.norm(te - tg) < m.diameter
            if "mssd" in want and spheres_overlap:
                out["mssd"][i, j] = E.mssd(Re, te, Rg, tg, m.pts, m.syms)
            if "mspd" in want:
                out["mspd"][i, j] = E.mspd(Re, te, Rg, tg, job.K, m.pts, m.syms)
            if "add" in want and spheres_overlap:
                fn = E.adi if m.symmetric else E.add
                out["add"][i, j] = fn(Re, te, Rg, tg, m.pts)
            if "vsd" in out and sphere_projections_overlap(0.5 * m.diameter, te, tg):
                rc = store.raycaster(g.obj_id)
                est = rc.render(Re, te, job.K, job.width, job.height)
                gt = rc.render(Rg, tg, job.K, job.width, job.height)
                out["vsd"][i, j] = vsd(est, gt, depth, job.K, delta, VSD_TAUS, m.diameter)
    return out


def image_errors(job: ImageJob, store: ModelStore, metrics: tuple[str, ...], delta: float) -> list[dict]:
    """Errors of every group of one image (see :func:`group_errors`)."""
    depth = None
    if "vsd" in metrics and job.depth_path is not None:
        depth = read_depth(job.depth_path, job.depth_scale)
        if depth.shape != (job.height, job.width):
            job.height, job.width = depth.shape
    return [group_errors(job, g, store, metrics, delta, depth) for g in job.groups]


_STORE: ModelStore | None = None  # the worker process's store
_LOCAL: dict[
    tuple[str, str | None, str | None], ModelStore
] = {}  # in-process stores, kept across evaluate() calls


def local_store(dataset: BopDataset) -> ModelStore:
    """This process's store for ``dataset`` (several results files share the loaded models and renderers)."""
    info = None if dataset.models_info_path is None else str(dataset.models_info_path.resolve())
    key = (str(dataset.root.resolve()), dataset.name, info)
    if key not in _LOCAL:
        _LOCAL[key] = ModelStore(dataset.root, dataset.name, info)
    return _LOCAL[key]


def _init_worker(root: str, name: str | None, models_info: str | None) -> None:
    global _STORE
    _STORE = ModelStore(root, name, models_info)


def _run_job(job: ImageJob, metrics: tuple[str, ...], delta: float) -> list[dict]:
    assert _STORE is not None
    return image_errors(job, _STORE, metrics, delta)


def run_jobs(
    jobs: list[ImageJob],
    dataset: BopDataset,
    metrics: tuple[str, ...],
    delta: float,
    workers: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> list[list[dict]]:
    """Errors for every job, in job order; ``workers`` ≥ 1 spreads the images over that many processes."""
    results: list[list[dict] | None] = [None] * len(jobs)
    if workers < 1 or len(jobs) <= 1:
        store = local_store(dataset)
        for k, job in enumerate(jobs):
            results[k] = image_errors(job, store, metrics, delta)
            if progress:
                progress(k + 1, len(jobs))
        return results  # type: ignore[return-value]
    import multiprocessing as mp

    # spawn: Open3D and torch keep thread pools that a fork would copy in a broken state
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(
        workers,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(
            str(dataset.root),
            dataset.name,
            dataset.models_info_path and str(dataset.models_info_path),
        ),
    ) as pool:
        futures = {pool.submit(_run_job, job, metrics, delta): k for k, job in enumerate(jobs)}
        for done, fut in enumerate(as_completed(futures), start=1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(done, len(jobs))
    return results  # type: ignore[return-value]
