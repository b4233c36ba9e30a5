"""Per-vertex colour for synthetic objects: print-like patterns on a finely subdivided copy of the mesh.

A procedural object's faces are large (a box side is two triangles), so its colour lives on a copy
refined by edge bisection (:func:`refine`: the same surface, the original vertices first, in order) and
painted from the model-frame position of each vertex (:func:`paint`): a base colour, one main pattern
(stripes, checker, a gradient or blocks), often a label band on one side, and a few "logo" patches that
break any symmetry of the shape. Colours are sRGB uint8, as BOP models store them (``red green blue``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from posereg.geometry.colour import SurfaceColour
from posereg.geometry.transforms import random_rotation

__all__ = ["ColourMesh", "paint", "paint_mesh", "refine", "refine_to_budget", "table_texture"]

MAX_VERTICES = 20000  # per painted object: a dataset renders them all in every image
EDGE_REL = 1.0 / 60.0  # the longest edge a painted mesh keeps, relative to its size (when in budget)


def _size(X: np.ndarray) -> float:
    """The length patterns scale with: the bounding box's diagonal (mm), ≥ the diameter, ≤ √3 × it."""
    return max(float(np.linalg.norm(np.ptp(X, axis=0))), 1e-6)


@dataclass
class ColourMesh:
    """A mesh with sRGB per-vertex colours: what an RGB render interpolates and a PLY stores."""

    vertices: np.ndarray  # (V, 3) mm
    faces: np.ndarray  # (F, 3)
    colours: np.ndarray  # (V, 3) uint8 sRGB

    def surface(self) -> SurfaceColour:
        """The same colours as a :class:`~posereg.geometry.colour.SurfaceColour` (per face corner, [0, 1])."""
        return SurfaceColour(corners=(self.colours / 255.0)[self.faces])  # (F, 3, 3)


# --- subdivision ---------------------------------------------------------------------------------------
# By split pattern (bit k set = edge k, corner k → corner k+1, is split): the rotation of the face's corners
# that brings it to a canonical pattern (1: edge ab; 3: edges ab and bc; 7: all), and that pattern.
_CASES = {1: (0, 1), 2: (1, 1), 4: (2, 1), 3: (0, 3), 6: (1, 3), 5: (2, 3), 7: (0, 7)}
# The faces each canonical pattern becomes: corners a, b, c of the rotated face are 0, 1, 2, the midpoints of
# its edges ab, bc, ca 3, 4, 5; the two-split pattern's quad (a, p, q, c) is cut along its shorter diagonal.
_SPLIT_FACES = {
    1: [(0, 3, 2), (3, 1, 2)],
    3: [(3, 1, 4)],  # + the quad (a, p, q, c)
    7: [(0, 3, 5), (3, 1, 4), (5, 4, 2), (3, 4, 5)],
}


def refine(vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_iter: int = 40) -> tuple:
    """Split every edge longer than ``max_edge`` at its midpoint until none is (conforming red-green
    bisection: a face with 1, 2 or 3 split edges becomes 2, 3 or 4 faces, so thin faces are split along
    their length only). Same surface, same winding; the input vertices come first, in order.
    Returns vertices (V', 3) float64 and faces (F', 3) int64.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    for _ in range(max_iter):
        a, b = F.ravel(), F[:, [1, 2, 0]].ravel()  # (3F,) each: edge k of every face, corner k → k + 1
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keys, inv = np.unique(lo * len(V) + hi, return_inverse=True)  # (E,), (3F,)
        uniq = np.stack([keys // len(V), keys % len(V)], axis=1)  # (E, 2)
        length = np.linalg.norm(V[uniq[:, 0]] - V[uniq[:, 1]], axis=1)  # (E,)
        per_face = length[inv.reshape(-1, 3)]  # (F, 3)
        longest = np.zeros(len(uniq), bool)  # split a face's longest edge only: slivers split in two
        longest[inv.reshape(-1, 3)[np.arange(len(F)), per_face.argmax(1)]] = True
        long = longest & (length > max_edge)
        if not long.any():
            break
        mid = np.full(len(uniq), -1, np.int64)
        mid[long] = len(V) + np.arange(int(long.sum()))
        V = np.vstack([V, 0.5 * (V[uniq[long, 0]] + V[uniq[long, 1]])])
        M = mid[inv.reshape(-1, 3)]  # (F, 3) midpoint of edge k of each face, -1 if unsplit
        pattern = (M >= 0) @ np.array([1, 2, 4])  # (F,)
        out = [F[pattern == 0]]
        for p, (r, canon) in _CASES.items():
            sel = pattern == p
            if not sel.any():
                continue
            order = (np.arange(3) + r) % 3
            corners = np.concatenate([F[sel][:, order], M[sel][:, order]], axis=1)  # (S, 6): a b c p q s
            out += [corners[:, list(t)] for t in _SPLIT_FACES[canon]]
            if canon == 3:
                a, pp, q, c = (corners[:, k] for k in (0, 3, 4, 2))
                aq = np.linalg.norm(V[a] - V[q], axis=1) <= np.linalg.norm(V[pp] - V[c], axis=1)  # (S,)
                out += [
                    np.where(aq[:, None], np.stack([a, pp, q], 1), np.stack([a, pp, c], 1)),
                    np.where(aq[:, None], np.stack([a, q, c], 1), np.stack([pp, q, c], 1)),
                ]
        F = np.concatenate(out)
    return V, F


_REFINED: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # by mesh content and budget: a seed's objects recur


def refine_to_budget(
    vertices: np.ndarray, faces: np.ndarray, max_vertices: int = MAX_VERTICES, edge_rel: float = EDGE_REL
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine` coarse to fine (edges ÷1.4 a step, from 1/16 of the size) down to ``edge_rel`` × the
    size (bbox diagonal), stopping at the last step within ``max_vertices`` (thin parts cost more). The
    result is kept per process by content, so a dataset generated again from the same objects refines once."""
    v, f = np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)
    key = hashlib.sha1(
        v.tobytes() + f.tobytes() + repr((v.shape, max_vertices, edge_rel)).encode()
    ).hexdigest()
    if key not in _REFINED:
        if len(_REFINED) >= 64:
            _REFINED.pop(next(iter(_REFINED)))
        _REFINED[key] = _refine_to_budget(v, f, max_vertices, edge_rel)
    V, F = _REFINED[key]
    return V.copy(), F.copy()


def _refine_to_budget(
    vertices: np.ndarray, faces: np.ndarray, max_vertices: int, edge_rel: float
) -> tuple[np.ndarray, np.ndarray]:
    D = _size(np.asarray(vertices, np.float64))
    edge, target = max(D / 16.0, edge_rel * D), edge_rel * D
    V, F = refine(vertices, faces, edge)
    while edge > target:
        edge = max(edge / 1.4, target)
        V2, F2 = refine(V, F, edge)
        if len(V2) > max_vertices:
            break
        V, F = V2, F2
    return V, F


# --- patterns ------------------------------------------------------------------------------------------
def _hsv(hue: np.ndarray, sat: np.ndarray, val: np.ndarray) -> np.ndarray:
    """HSV (N,) each in [0, 1] → RGB (N, 3) in [0, 1]."""
    k = (hue[:, None] * 6.0 + np.array([5.0, 3.0, 1.0])) % 6.0  # (N, 3)
    return val[:, None] * (1.0 - sat[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0))


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` print colours (n, 3) in [0, 1]: mostly saturated hues, sometimes white, black or grey."""
    hue = rng.uniform(0.0, 1.0, n)
    sat = np.where(rng.random(n) < 0.25, rng.uniform(0.0, 0.15, n), rng.uniform(0.45, 1.0, n))
    val = np.where(rng.random(n) < 0.15, rng.uniform(0.05, 0.2, n), rng.uniform(0.45, 1.0, n))
    return _hsv(hue, sat, val)


def _unit(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def _main_pattern(X: np.ndarray, D: float, rng: np.random.Generator, base: np.ndarray) -> np.ndarray:
    """One of stripes, checker, gradient, blocks over model-frame points X (V, 3): colours (V, 3)."""
    c = base.copy()  # (V, 3)
    other = _palette(rng, 4)  # (4, 3)
    kind = rng.choice(["stripes", "checker", "gradient", "blocks"])
    if kind == "stripes":
        s = X @ _unit(rng) / (D * rng.uniform(0.08, 0.25)) + rng.uniform()  # (V,) in periods
        c[(s % 1.0) < rng.uniform(0.3, 0.7)] = other[0]
    elif kind == "checker":
        cell = np.floor(X @ random_rotation(rng).T / (D * rng.uniform(0.08, 0.2)))  # (V, 3)
        c[cell.sum(1).astype(np.int64) % 2 == 1] = other[0]
    elif kind == "gradient":
        s = X @ _unit(rng)  # (V,)
        w = ((s - s.min()) / max(np.ptp(s), 1e-9))[:, None]  # (V, 1) 0 → 1 across the object
        c = (1.0 - w) * base + w * other[0]
    else:  # blocks: a few boxes of colour, axis-aligned in a random frame
        pts = X @ random_rotation(rng).T  # (V, 3)
        lo, hi = pts.min(0), pts.max(0)
        for k in range(int(rng.integers(2, 5))):
            start = rng.uniform(lo, hi)  # (3,)
            end = start + rng.uniform(0.15, 0.5, 3) * (hi - lo)
            c[np.all((pts >= start) & (pts <= end), axis=1)] = other[k % len(other)]
    return c


def _label(X: np.ndarray, c: np.ndarray, rng: np.random.Generator) -> None:
    """A label band across one side (along a bbox axis, on one half), with two lines of "text" on it."""
    ax = int(rng.integers(3))
    side = int(rng.integers(3))
    lo, hi = X[:, ax].min(), X[:, ax].max()
    w = rng.uniform(0.25, 0.5) * (hi - lo)
    a = rng.uniform(lo, hi - w)
    sign = rng.choice([-1.0, 1.0])
    band = (X[:, ax] >= a) & (X[:, ax] <= a + w) & (sign * X[:, side] > 0)  # (V,)
    ink, paper = _palette(rng, 2)
    c[band] = paper
    for frac in rng.uniform(0.15, 0.85, 2):  # "text" lines
        m = a + frac * w
        c[band & (np.abs(X[:, ax] - m) < 0.05 * w)] = ink


def _logos(X: np.ndarray, c: np.ndarray, D: float, rng: np.random.Generator, n: int) -> None:
    """``n`` patches (disc, ring or square) centred on random surface vertices."""
    for colour in _palette(rng, n):
        centre = X[int(rng.integers(len(X)))]
        r = D * rng.uniform(0.05, 0.12)
        shape = rng.choice(["disc", "ring", "square"])
        if shape == "square":
            dist = np.abs((X - centre) @ random_rotation(rng).T).max(1)  # (V,) Chebyshev
        else:
            dist = np.linalg.norm(X - centre, axis=1)  # (V,)
        inside = dist < r if shape != "ring" else (dist < r) & (dist > 0.55 * r)
        c[inside] = colour


def paint(
    vertices: np.ndarray,
    rng: np.random.Generator,
    base: np.ndarray | None = None,
    logos: tuple[int, int] = (1, 4),
) -> np.ndarray:
    """Print-like sRGB colours (V, 3) uint8 for model-frame vertices (V, 3) mm, deterministic under ``rng``.

    base: the base colour (3,) in [0, 1] (default: drawn); logos: (min, max) number of logo patches.
    """
    X = np.asarray(vertices, np.float64)
    D = _size(X)
    b = _palette(rng, 1)[0] if base is None else np.asarray(base, np.float64)
    c = _main_pattern(X, D, rng, np.broadcast_to(b, X.shape))
    if rng.random() < 0.7:
        _label(X, c, rng)
    _logos(X, c, D, rng, int(rng.integers(logos[0], logos[1] + 1)))
    return np.clip(np.round(c * 255.0), 0, 255).astype(np.uint8)


def paint_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    rng: np.random.Generator,
    max_vertices: int = MAX_VERTICES,
    base: np.ndarray | None = None,
    logos: tuple[int, int] = (1, 4),
    edge_rel: float = EDGE_REL,
) -> ColourMesh:
    """The mesh refined to the vertex budget (:func:`refine_to_budget`) and painted (:func:`paint`)."""
    V, F = refine_to_budget(vertices, faces, max_vertices, edge_rel)
    return ColourMesh(V, F, paint(V, rng, base, logos))


def table_texture(rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """A random table top, world xy (N, 2) mm → sRGB (N, 3) in [0, 1]: muted colours, plain with a slow
    gradient, wood grain, or a checked cloth of 25–80 mm squares."""
    c1 = _hsv(rng.uniform(0, 1, 1), rng.uniform(0.05, 0.45, 1), rng.uniform(0.3, 0.8, 1))[0]  # (3,)
    c2 = np.clip(c1 * rng.uniform(0.55, 0.85) + rng.uniform(-0.05, 0.05, 3), 0.0, 1.0)  # a darker tone
    a = rng.uniform(0.0, 2 * np.pi)
    d = np.array([np.cos(a), np.sin(a)])  # (2,) the pattern's direction on the table
    kind = rng.choice(["plain", "wood", "checker"], p=[0.4, 0.35, 0.25])
    if kind == "plain":
        return lambda xy: c1 + np.clip(xy @ d / 4000.0, -0.5, 0.5)[:, None] * (c2 - c1)
    if kind == "wood":
        period, wave = rng.uniform(20.0, 60.0), rng.uniform(60.0, 200.0)

        def wood(xy: np.ndarray) -> np.ndarray:
            along, across = xy @ d, xy @ np.array([-d[1], d[0]])  # (N,) each
            w = 0.5 + 0.5 * np.sin(2 * np.pi * across / period + 2.0 * np.sin(along / wave))  # (N,)
            return c1 + w[:, None] * (c2 - c1)

        return wood
    cell = rng.uniform(25.0, 80.0)
    R = np.array([[d[0], -d[1]], [d[1], d[0]]])
    return lambda xy: np.where((np.floor(xy @ R / cell).sum(1) % 2 == 0)[:, None], c1, c2)
