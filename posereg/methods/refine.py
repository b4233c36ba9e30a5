"""ICP refinement that composes with any registration method (docs/DESIGN.md §4).

``Verified(method)`` runs the method (batched), then per instance (batched steps: methods/verify.py): its
first ``candidates`` poses, near-duplicates (< 5°, < 5 % of the diameter) once, are all aligned point-to-plane
and ranked by the scene points' truncated mean distance to the model plus, with a :class:`View`, the
silhouette (off the mask) and free-space (in front of the observed depth) terms; the best ``keep`` are aligned
on every scene point, the mask pulling the silhouette back (depth and mask as L1 costs), and the best by the
same ranking is the pose (no view: Open3D ICP at half the distance), scored by its fitness. Why: the right
pose is often in an ICP basin of some hypothesis, not the first pick, so every hypothesis is aligned before
any is chosen. With a colour image and a coloured model the ranking also weighs how well the model's colours
match the image (:class:`~posereg.methods.verify.ColourMatch`, on samples denser than the silhouette's), the
best pick's turns that depth cannot tell apart (:mod:`posereg.methods.turns`) join the picks when their
colour says so, and about a continuous axis the alignment steps leave the turn alone (depth hardly constrains
it, so its noise would set it) while the pose is swept all round the axis for the print to place; without
either, every step is the depth-only one. Measurements: docs/EXPERIMENTS.md,
"Design notes moved from the code" and session 18."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from posereg import diskcache
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.clouds import CloudParams
from posereg.geometry.colour import SurfaceColour, colours_at, print_spread
from posereg.geometry.surface import (
    SurfaceCache,
    SurfaceDistance,
    SurfaceGrid,
    SurfaceParams,
    model_key,
    scene_cloud,
)
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.confidence import Confidence
from posereg.methods.config import VerifyConfig
from posereg.methods.icp import run_icp
from posereg.methods.turns import about, continuous_axes, model_turns
from posereg.methods.verify import ColourMatch, MaskPull, Silhouette, align_batch, distinct, surface_fitness

ICP_MODES = ("point", "plane")
TARGET_POINTS = CloudParams().n_target  # a full target cloud: what the evidence's support is a share of


class Verified(RegistrationMethod):
    """``method`` followed by verification + ICP; timings gain 'icp', matches are the inner method's.

    ``config``: every constant of the stages (:class:`~posereg.methods.config.VerifyConfig`).
    ``no_view_icp``: the Open3D ICP ('point'-to-point as the official code, or point-to-'plane' on the mesh
    normals) that ends refinement when no :class:`View` is given; with a view the mask-aware alignment is the
    last stage and it does not run. ``candidates``: how many of the method's ranked poses are verified
    (default its ``default_candidates``). ``confidence``: the map from the final pose's evidence to its
    score, the probability that it is right (default: the shipped calibration, methods/confidence.py).
    """

    def __init__(
        self,
        method: RegistrationMethod,
        no_view_icp: str = "point",
        config: VerifyConfig = VerifyConfig(),
        surface: SurfaceParams = SurfaceParams(),
        candidates: int | None = None,
        confidence: Confidence | None = None,
    ):
        if no_view_icp not in ICP_MODES:
            raise ValueError(f"ICP mode must be one of {ICP_MODES}, got {no_view_icp!r}")
        candidates = method.default_candidates if candidates is None else candidates
        if candidates < 1:
            raise ValueError(f"candidates must be at least 1, got {candidates}")
        self.candidates = int(candidates)
        self.method = method
        self.no_view_icp = no_view_icp
        self.config = config
        self.surfaces = SurfaceCache(surface)  # every stage's correspondences and the ranking
        silhouette = SurfaceParams(n_samples=config.silhouette_samples, voxel_rel=config.silhouette_voxel_rel)
        self.silhouette_surfaces = SurfaceCache(silhouette)  # samples with normals, projected into the view
        colour = SurfaceParams(n_samples=config.colour_samples, voxel_rel=config.silhouette_voxel_rel)
        self.colour_surfaces = SurfaceCache(colour)  # the denser samples whose colours are compared
        # per model and colour: the (S, 3) colours of those samples, their chromaticity and log-luminance std
        self._sample_colours: dict[tuple, tuple[np.ndarray, float, float]] = {}
        self._digests: dict[int, tuple[SurfaceColour, str]] = {}  # id → (the colour, its digest)
        self._model_turns: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # per model: turns, axes
        self.name = f"{method.name}+icp" + ("-plane" if no_view_icp == "plane" else "")
        self.confidence = confidence if confidence is not None else Confidence.shipped()

    @property
    def keep(self) -> int:
        """How many best-ranked coarse poses are refined on every scene point."""
        return self.config.keep

    @property
    def max_distance_mm(self) -> float:
        return self.config.max_distance_mm

    def refine(
        self,
        model: ObjectModel,
        target: np.ndarray,
        coarse: RegistrationResult,
        view: View | None = None,
    ) -> RegistrationResult:
        """Coarse alignment of the first ``candidates`` poses, then fine ICP from the best ``keep``."""
        t0 = time.perf_counter()
        cfg = self.config
        scene, _ = scene_cloud(target)
        points = np.asarray(scene.points)  # (P, 3) distinct target points, camera frame, mm
        starts = coarse.transformation[None]  # (1, 4, 4)
        if coarse.candidates is not None and self.candidates > 1:
            starts = np.concatenate([starts, coarse.candidates[1 : self.candidates]])  # (H, 4, 4)
            starts = starts[self._distinct(starts, model)]  # near-duplicates align alike: once, the first
        d = cfg.max_distance_mm
        surface = self.surfaces.get(model)
        normals = np.asarray(surface.normals)  # (S, 3) unit normals of the dense samples
        coarse_mm = cfg.coarse_distances_mm
        near, fine = self.surfaces.grid(model, max(coarse_mm)), self.surfaces.index(model)
        rng = np.random.default_rng(0)  # the subset depends on the cloud only
        perm = rng.permutation(len(points))
        sub = points[perm[: cfg.coarse_points]]  # (≤ coarse_points, 3)
        sil = None if view is None else Silhouette(view, d, cfg.silhouette_radius_px)
        samples = self._silhouette_samples(model) if sil is not None else None
        colour = self._colour_match(model, view, sil)
        # with colour the print, not the depth's noise, turns the pose about a continuous axis
        fixed = self._turns(model)[1][:, :3] if colour is not None else None  # (C, 3) or None
        aligned = align_batch(
            near, normals, sub, starts, coarse_mm, cfg.coarse_iterations, config=cfg, fixed_axes=fixed
        )
        cost = self._cost(fine, sil, samples, colour)
        picks = [0]  # one start (RANSAC, FGR, ICP): nothing to rank
        rank_pts = points[perm[: cfg.rank_points]]
        if len(aligned) > 1:
            ranking = cost(rank_pts, aligned)  # (H,)
            order = np.argsort(ranking, kind="stable")  # ties: the better start
            picks = [order[i] for i in self._distinct(aligned[order], model)][: cfg.keep]
        if colour is not None:  # the picks' turns that depth cannot tell apart
            aligned, picks = self._turned(
                model, colour, aligned, picks, near, normals, sub, cost, rank_pts, fixed
            )
        pull, floor = None, None
        if sil is not None and samples is not None:  # the mask at the ranking cost's rate, both as L1 costs
            pull = MaskPull(sil, *samples, weight=cfg.pull_weight, max_px=cfg.pull_max_px)
            floor = cfg.l1_floor
        fine_mm = (cfg.fine_distance_mm,)
        refined = align_batch(
            fine,
            normals,
            points,
            aligned[picks],
            fine_mm,
            cfg.fine_iterations,
            pull,
            floor,
            cfg,
            fixed_axes=fixed,
        )
        # ties keep the better-ranked pick
        costs = cost(points, refined)  # (K,)
        T = refined[int(np.argmin(costs))]
        if colour is not None:  # depth cannot place a turn about a continuous axis: the print does
            T = self._sweep_axes(model, T, points, rank_pts, cost)
        if pull is None:  # with the view, a depth-only polish would pull the pose off the mask again
            polish = (cfg.polish_distance_mm,)
            T, _ = run_icp(scene, surface, T, polish, self.no_view_icp, cfg.polish_iterations)
        fitness = float(surface_fitness(fine, points, T[None], d)[0][0])
        if fitness <= 0.0:  # no scene point near the model: a pose, but not one the data supports
            raise PoseregError(f"ICP found no correspondences within {d:.0f} mm of the refined pose")
        evidence = self._evidence(model, T, refined, costs, points, fine, sil, samples, colour, fitness)
        dt = time.perf_counter() - t0
        return RegistrationResult.from_pose(
            T,
            fitness,
            score=self.confidence(evidence),
            matches=coarse.matches,
            match_points=coarse.match_points,
            timings={**coarse.timings, "icp": coarse.timings.get("icp", 0.0) + dt},
            evidence=evidence,
        )

    def _evidence(
        self,
        model: ObjectModel,
        T: np.ndarray,
        refined: np.ndarray,
        costs: np.ndarray,
        points: np.ndarray,
        fine: SurfaceDistance,
        sil: Silhouette | None,
        samples: tuple[np.ndarray, np.ndarray] | None,
        colour: ColourMatch | None,
        fitness: float,
    ) -> dict[str, float]:
        """What the data say of the final pose T (4, 4), each in [0, 1] or [−1, 1], for its confidence: the
        fitness; the truncated mean distance over the ranking cap; the silhouette and free-space terms (0
        with no view); the colour correlation (0 with none); how much worse the best *other* refined pose
        ranks (``gap``, 1 when there is none: an ambiguous pose has a rival close behind); the share of the
        target cloud's size that is distinct points (``support``)."""
        cfg, P = self.config, T[None]
        out = {"fitness": fitness, "distance": float(surface_fitness(fine, points, P, cfg.rank_cap_mm)[1][0])}
        out["distance"] /= cfg.rank_cap_mm
        out["silhouette"] = float(sil.excess(*samples, P)[0]) if sil is not None and samples else 0.0
        out["free_space"] = float(sil.free_space(*samples, P)[0]) if sil is not None and samples else 0.0
        out["colour"] = float(colour.correlation(P)[0]) if colour is not None else 0.0
        order = np.argsort(costs, kind="stable")
        rivals = [order[i] for i in self._distinct(refined[order], model)][1:]
        out["gap"] = float(min(costs[rivals[0]] - costs[order[0]], 1.0)) if rivals else 1.0
        out["support"] = min(len(points) / TARGET_POINTS, 1.0)
        return out

    def _distinct(self, poses: np.ndarray, model: ObjectModel) -> list[int]:
        """:func:`~posereg.methods.verify.distinct` at the config's duplicate tolerances."""
        return distinct(poses, model.diameter, self.config.duplicate_deg, self.config.duplicate_rel)

    def _silhouette_samples(self, model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
        """The model's samples (S, 3) and unit normals (S, 3) that are projected into the view."""
        cloud = self.silhouette_surfaces.get(model)
        return np.asarray(cloud.points), np.asarray(cloud.normals)

    def _colour_match(
        self, model: ObjectModel, view: View | None, sil: Silhouette | None
    ) -> ColourMatch | None:
        """The colour term of ``model`` in ``view`` (its silhouette ``sil``), when the config weighs colour,
        the view has an image and the model carries a print; else None (depth only)."""
        cfg = self.config
        if cfg.colour_weight <= 0 or view is None or view.rgb is None or model.colour is None or sil is None:
            return None
        kind, colours = self._print(model)
        if kind is None:  # no print in hue nor luminance
            return None
        luminance = kind == "luminance"
        floor = cfg.colour_luma_std_floor if luminance else cfg.colour_std_floor
        points, normals = self._colour_samples(model)
        return ColourMatch(
            sil, view.rgb, points, normals, colours, cfg.colour_blur_px, cfg.colour_inset_px, floor, luminance
        )

    def matches_colour(self, model: ObjectModel) -> bool:
        """Whether the colour term runs for ``model`` (given an image): it weighs colour and the model's
        colours carry a print, in hue or in luminance (a one-colour model is left to depth)."""
        if self.config.colour_weight <= 0 or model.colour is None:
            return False
        return self._print(model)[0] is not None

    def _colour_samples(self, model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
        """The model's samples (S, 3) and unit normals (S, 3) whose colours are compared with the image."""
        cloud = self.colour_surfaces.get(model)
        return np.asarray(cloud.points), np.asarray(cloud.normals)

    def _print(self, model: ObjectModel) -> tuple[str | None, np.ndarray]:
        """What the model's colours (S, 3) at its colour samples are matched in: "chromaticity",
        "luminance" (an achromatic print: black on white) or None (no print); and those colours."""
        cfg = self.config
        assert model.colour is not None
        key = (*model_key(model), self._digest(model.colour))
        if key not in self._sample_colours:
            colours = self._stored_colours(model, self._colour_samples(model)[0], key[-1])
            self._sample_colours[key] = (colours, *print_spread(colours))
        colours, chroma_std, luma_std = self._sample_colours[key]
        if chroma_std < cfg.colour_luma_max_chroma_std and luma_std >= cfg.colour_luma_min_std:
            return "luminance", colours
        return (None if chroma_std < cfg.colour_min_chroma_std else "chromaticity"), colours

    def _digest(self, colour: SurfaceColour) -> str:
        """``colour.digest()`` once per colour object (it hashes every corner colour or texel)."""
        held = self._digests.get(id(colour))
        if held is None or held[0] is not colour:
            held = self._digests[id(colour)] = (colour, colour.digest())
        return held[1]

    def _stored_colours(self, model: ObjectModel, points: np.ndarray, digest: str) -> np.ndarray:
        """The model's colours (S, 3) at its colour samples ``points`` (S, 3), kept on disk per mesh and
        colour (each export builds its method afresh: the lookup was what a model's first instance paid)."""
        assert model.colour is not None
        p = self.colour_surfaces.params
        spec = ("sample-colours", digest, p.n_samples, p.seed, float(p.voxel_rel), len(points))
        mesh = diskcache.mesh_hash(model.vertices, model.faces)
        stored = diskcache.load("colours", mesh, spec, {"colours": (len(points), 3)})
        if stored is not None:
            return stored["colours"].astype(np.float64)
        colours = colours_at(model.vertices, model.faces, model.colour, points)  # (S, 3)
        diskcache.save("colours", mesh, spec, {"colours": colours})
        return colours

    def _turned(
        self,
        model: ObjectModel,
        colour: ColourMatch,
        aligned: np.ndarray,
        picks: list,
        near: SurfaceGrid,
        normals: np.ndarray,
        sub: np.ndarray,
        cost: Callable,
        rank_pts: np.ndarray,
        fixed: np.ndarray | None = None,
    ) -> tuple[np.ndarray, list]:
        """The coarse poses (H', 4, 4) and new picks once the best picks' turns are in: each turn (of
        ``colour_turned`` picks, :mod:`posereg.methods.turns`) kept only when its colour correlation beats
        the pick it turns by ``colour_turn_margin`` (a turn that only depth noise or a print repeated on both
        sides favours stays out), the kept aligned coarsely, then all ranked again."""
        cfg = self.config
        turns, _ = self._turns(model)  # (K, 4, 4) model frame
        src = aligned[picks[: cfg.colour_turned]]  # (n, 4, 4)
        turned = (src[:, None] @ turns[None]).reshape(-1, 4, 4)  # (n·K, 4, 4)
        r_src = colour.correlation(src)  # (n,)
        r_turned = colour.correlation(turned).reshape(len(src), len(turns))  # (n, K)
        better = (r_turned >= r_src[:, None] + cfg.colour_turn_margin).reshape(-1)  # (n·K,)
        if not better.any():
            return aligned, picks
        coarse_mm, steps = cfg.coarse_distances_mm, cfg.coarse_iterations
        kept = align_batch(near, normals, sub, turned[better], coarse_mm, steps, config=cfg, fixed_axes=fixed)
        pool = np.concatenate([aligned[picks], kept])  # (keep + kept turns, 4, 4)
        order = np.argsort(cost(rank_pts, pool), kind="stable")
        return pool, [order[i] for i in self._distinct(pool[order], model)][: cfg.keep]

    def _turns(self, model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
        """The model's turns (K, 4, 4) and continuous axes (C, 6) (:mod:`posereg.methods.turns`), once."""
        key = model_key(model)
        if key not in self._model_turns:
            samples = self._silhouette_samples(model)[0]  # their principal axes
            turns = model_turns(model, samples, self.config.colour_axis_step_deg)
            self._model_turns[key] = (turns, continuous_axes(model))
        return self._model_turns[key]

    def _sweep_axes(
        self, model: ObjectModel, T: np.ndarray, points: np.ndarray, rank_pts: np.ndarray, cost: Callable
    ) -> np.ndarray:
        """The pose ``T`` turned about each continuous axis of the model, whichever ranks best: first every
        ``colour_axis_step_deg`` step about it, ranked on the ranking's scene points ``rank_pts`` (the print
        may sit anywhere around a can), then ± each of the config's sweep steps in turn on every scene point
        ``points`` (the turns leave the depth fit as it is; the colour moves)."""
        cfg = self.config
        at = None  # the cost of T as it is, kept while T stays
        for row in self._turns(model)[1]:
            steps = np.radians(np.arange(0.0, 360.0 - 1e-9, cfg.colour_axis_step_deg))  # (n,) T first
            turned = np.stack([T @ about(row[:3], row[3:], d) for d in steps])  # (n, 4, 4)
            best = int(np.argmin(cost(rank_pts, turned)))  # ties: the pose as it was
            T, at = (T, at) if best == 0 else (turned[best], None)
            for step in cfg.colour_sweep_deg:
                rad = np.radians(step)
                turned = np.stack([T @ about(row[:3], row[3:], d) for d in (rad, -rad)])  # (2, 4, 4)
                at = cost(points, T[None]) if at is None else at  # (1,)
                costs = np.concatenate([at, cost(points, turned)])  # (3,)
                best = int(np.argmin(costs))  # ties: the pose as it was
                T, at = (T, at) if best == 0 else (turned[best - 1], costs[best : best + 1])
        return T

    def _cost(
        self,
        fine: SurfaceDistance,
        sil: Silhouette | None,
        samples: tuple[np.ndarray, np.ndarray] | None,
        colour: ColourMatch | None = None,
    ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """What candidates are ranked by (lower is better): the scene points' mean distance to the surface
        truncated at the config's rank_cap_mm, over that cap, plus silhouette_weight × the silhouette excess
        and free_space_weight × the free-space term of the model's ``samples`` (points, normals) when the
        view is known, plus colour_weight × (1 − colour correlation) / 2 with ``colour``. The returned
        function maps scene points (P, 3) and poses (H, 4, 4) → (H,)."""
        cfg = self.config
        tau = cfg.rank_cap_mm
        if sil is None or samples is None:
            return lambda pts, poses: surface_fitness(fine, pts, poses, tau)[1] / tau

        def cost(pts: np.ndarray, poses: np.ndarray) -> np.ndarray:
            trunc = surface_fitness(fine, pts, poses, tau)[1] / tau  # (H,) in [0, 1]
            cost = trunc + cfg.silhouette_weight * sil.excess(*samples, poses)
            if cfg.free_space_weight:
                cost = cost + cfg.free_space_weight * sil.free_space(*samples, poses, cfg.free_space_inset_px)
            if colour is not None:
                cost = cost + cfg.colour_weight * (1.0 - colour.correlation(poses)) / 2.0  # r in [−1, 1]
            return cost

        return cost

    def register(
        self,
        model: ObjectModel,
        target: np.ndarray,
        init: np.ndarray | None = None,
        view: View | None = None,
    ) -> RegistrationResult:
        return self.refine(model, target, self.method.register(model, target, init, view), view)

    def register_batch(
        self,
        models: Sequence[ObjectModel],
        targets: Sequence[np.ndarray],
        inits: Sequence[np.ndarray | None] | None = None,
        views: Sequence[View | None] | None = None,
    ) -> list[RegistrationResult]:
        views = list(views) if views is not None else [None] * len(models)
        coarse = self.method.register_batch(models, targets, inits, views)
        return [self.refine(m, y, c, v) for m, y, c, v in zip(models, targets, coarse, views, strict=True)]
