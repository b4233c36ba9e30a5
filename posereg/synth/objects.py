"""Procedural, asymmetric object models for the synthetic dataset (trimesh, mm).

Each object is a union (``trimesh.util.concatenate``) of watertight primitives — boxes, cylinders,
capsules, cones, tori — with offsets that break every rotational and mirror symmetry, so its pose is
unique (models_info needs no symmetries) and the registration problem is well posed. Overlapping parts
are fine: the depth renderer ray-casts, it needs no boolean union. Shapes are built at a nominal size
with random proportions, then scaled to a target diameter; the model frame is centred on its bounding
box, as BOP models are. :data:`SYMMETRIC_KINDS` (a plain box, a can) are the opposite: symmetric in shape,
for datasets where only their colour (:mod:`posereg.synth.paint`) tells their pose.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from posereg.geometry.transforms import axis_angle, diameter_of

__all__ = [
    "OBJECT_KINDS",
    "SYMMETRIC_KINDS",
    "make_object",
    "procedural_objects",
    "object_diameters",
    "symmetric_objects",
]

_SECTIONS = 40  # facets around cylinders/cones: smooth silhouettes at ≤ 400 mm and 0.5 m


def _T(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot(axis, deg: float) -> np.ndarray:
    return axis_angle(np.asarray(axis, dtype=np.float64), np.radians(deg))


def _box(size, R=None, t=(0, 0, 0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=_T(R, t))


def _cyl(radius: float, height: float, R=None, t=(0, 0, 0)) -> trimesh.Trimesh:
    """Cylinder along its local z axis, centred at ``t``."""
    return trimesh.creation.cylinder(radius=radius, height=height, sections=_SECTIONS, transform=_T(R, t))


def _capsule(radius: float, height: float, R=None, t=(0, 0, 0)) -> trimesh.Trimesh:
    m = trimesh.creation.capsule(height=height, radius=radius, count=[_SECTIONS // 2, _SECTIONS // 2])
    m.apply_translation([0, 0, -height / 2])  # trimesh's capsule starts at z = 0; centre it
    m.apply_transform(_T(R, t))
    return m


def _cone(radius: float, height: float, R=None, t=(0, 0, 0)) -> trimesh.Trimesh:
    """Cone along local z, base at ``t``, apex at ``t + height·z``."""
    return trimesh.creation.cone(radius=radius, height=height, sections=_SECTIONS, transform=_T(R, t))


def _torus(major: float, minor: float, R=None, t=(0, 0, 0)) -> trimesh.Trimesh:
    m = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=32, minor_sections=12)
    m.apply_transform(_T(R, t))
    return m


# Each builder draws its proportions from ``u(lo, hi)`` and returns primitives at a nominal ~100 mm size.
Uniform = Callable[[float, float], float]


def _l_bracket(u: Uniform) -> list[trimesh.Trimesh]:
    """Unequal-legged L plate with a gusset and a boss on one face only."""
    a, b, w, th = u(90, 110), u(50, 65), u(35, 45), u(8, 12)
    return [
        _box((a, w, th), t=(a / 2, 0, th / 2)),  # long leg along x
        _box((th, w, b), t=(th / 2, 0, b / 2)),  # short leg along z
        _box(
            (th, w * 0.3, b * 0.6), R=_rot([0, 1, 0], 45), t=(b * 0.25, -w * 0.3, b * 0.25)
        ),  # gusset, off-centre
        _cyl(w * 0.18, th * 1.6, t=(a * 0.7, w * 0.15, th * 1.3)),  # boss on the top face, off the mid-plane
    ]


def _jug(u: Uniform) -> list[trimesh.Trimesh]:
    """Mug-like body with a handle, a spout 140° away from it, and an off-axis lid knob."""
    r, h = u(32, 38), u(85, 100)
    sp = np.radians(u(130, 150))
    return [
        _cyl(r, h, t=(0, 0, h / 2)),
        _torus(h * 0.28, r * 0.18, R=_rot([1, 0, 0], 90), t=(r, 0, h * 0.55)),  # handle in the xz plane
        _cone(
            r * 0.3,
            r * 0.8,
            R=_rot([-np.sin(sp), np.cos(sp), 0], 70),
            t=(0.85 * r * np.cos(sp), 0.85 * r * np.sin(sp), h * 0.85),
        ),  # spout
        _capsule(r * 0.15, r * 0.5, R=_rot([0, 1, 0], 90), t=(-r * 0.2, -r * 0.35, h + r * 0.12)),  # lid knob
    ]


def _drill(u: Uniform) -> list[trimesh.Trimesh]:
    """Pistol-grip drill: grip, barrel, chuck cone, battery pack, trigger and a side switch."""
    L, gh = u(95, 110), u(70, 85)
    return [
        _box((28, 32, gh), R=_rot([0, 1, 0], -12), t=(0, 0, gh / 2)),  # grip, raked back
        _cyl(20, L, R=_rot([0, 1, 0], 90), t=(L * 0.3, 0, gh + 12)),  # barrel along x
        _cone(10, 22, R=_rot([0, 1, 0], 90), t=(L * 0.8, 0, gh + 12)),  # chuck
        _box((52, 44, 20), t=(6, 0, -8)),  # battery, set forward
        _box((8, 8, 16), t=(20, 0, gh - 12)),  # trigger
        _capsule(5, 14, R=_rot([1, 0, 0], 90), t=(-8, 22, gh + 14)),  # switch on one side only
    ]


def _hammer(u: Uniform) -> list[trimesh.Trimesh]:
    """Handle with a head: round striking face on one end, tapered claw on the other, a side lug."""
    hl, hw = u(140, 170), u(55, 70)
    return [
        _capsule(9, hl, t=(0, 0, hl / 2)),  # handle along z
        _box((hw, 22, 26), t=(hw * 0.1, 0, hl)),  # head block, shifted toward the face
        _cyl(13, 18, R=_rot([0, 1, 0], 90), t=(hw * 0.6 + 9, 0, hl)),  # striking face
        _cone(11, 34, R=_rot([0, 1, 0], -100), t=(-hw * 0.4, 0, hl + 4)),  # claw, bent down
        _box((12, 18, 20), t=(hw * 0.15, 16, hl - 24)),  # lug on one side of the neck
    ]


def _camera(u: Uniform) -> list[trimesh.Trimesh]:
    """Camera body with an off-centre lens, a viewfinder hump, a grip and a button."""
    W, H, D = u(110, 125), u(70, 80), u(40, 48)
    return [
        _box((W, D, H)),
        _cyl(H * 0.3, D * 0.9, R=_rot([1, 0, 0], 90), t=(W * 0.12, -D * 0.9, -H * 0.05)),  # lens along -y
        _box((W * 0.3, D * 0.7, H * 0.25), t=(-W * 0.05, 0, H * 0.6)),  # viewfinder hump
        _box((W * 0.18, D * 0.5, H * 0.9), t=(-W * 0.45, -D * 0.55, -H * 0.02)),  # grip on the left front
        _cyl(6, 8, t=(W * 0.32, D * 0.15, H * 0.54)),  # shutter button
    ]


def _pipe_tee(u: Uniform) -> list[trimesh.Trimesh]:
    """Pipe fitting: main run, a thinner off-centre branch, a flange at one end and an elbow stub."""
    L, r = u(130, 150), u(16, 20)
    bx = L * u(0.15, 0.25)
    return [
        _cyl(r, L, R=_rot([0, 1, 0], 90)),  # main run along x
        _cyl(r * 0.7, L * 0.45, t=(bx, 0, L * 0.225)),  # branch along +z, off-centre
        _cyl(r * 1.6, 8, R=_rot([0, 1, 0], 90), t=(-L / 2, 0, 0)),  # flange at the -x end
        _cyl(r * 0.6, L * 0.3, R=_rot([1, 0, 0], 90), t=(bx, L * 0.15, L * 0.4)),  # elbow stub along +y
    ]


def _stack(u: Uniform) -> list[trimesh.Trimesh]:
    """Three stacked blocks, each turned and offset, topped by a tilted capsule."""
    return [
        _box((u(90, 100), u(60, 70), 30), t=(0, 0, 15)),
        _box((u(55, 65), u(40, 45), 26), R=_rot([0, 0, 1], u(20, 35)), t=(12, 6, 43)),
        _box((30, 24, 22), R=_rot([0, 0, 1], -u(40, 55)), t=(-4, 14, 67)),
        _capsule(7, 40, R=_rot([1, 1, 0], 60), t=(20, -5, 85)),
    ]


_BUILDERS: dict[str, Callable[[Uniform], list[trimesh.Trimesh]]] = {
    "l_bracket": _l_bracket,
    "jug": _jug,
    "drill": _drill,
    "hammer": _hammer,
    "camera": _camera,
    "pipe_tee": _pipe_tee,
    "stack": _stack,
}
OBJECT_KINDS: tuple[str, ...] = tuple(_BUILDERS)


def _plain_box(u: Uniform) -> list[trimesh.Trimesh]:
    """A carton: three distinct side lengths, so its shape is symmetric under the three 180° flips only."""
    return [_box((100.0, u(55, 80), u(25, 45)))]


def _can(u: Uniform) -> list[trimesh.Trimesh]:
    """A tin can: symmetric under every turn about its axis and under the flip end over end."""
    return [_cyl(u(28, 45), 100.0)]


_SYMMETRIC: dict[str, Callable[[Uniform], list[trimesh.Trimesh]]] = {"box": _plain_box, "can": _can}
SYMMETRIC_KINDS: tuple[str, ...] = tuple(_SYMMETRIC)


def make_object(kind: str, diameter_mm: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """One object of ``kind`` (:data:`OBJECT_KINDS` or :data:`SYMMETRIC_KINDS`) with random proportions,
    scaled to ``diameter_mm``, centred on its bbox."""
    builder = _BUILDERS.get(kind) or _SYMMETRIC.get(kind)
    if builder is None:
        known = ", ".join(OBJECT_KINDS + SYMMETRIC_KINDS)
        raise ValueError(f"unknown object kind {kind!r}; known: {known}")
    mesh = trimesh.util.concatenate(builder(lambda lo, hi: float(rng.uniform(lo, hi))))
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(diameter_mm / diameter_of(mesh.vertices))
    return mesh


def object_diameters(n: int, rng: np.random.Generator, lo: float = 100.0, hi: float = 300.0) -> np.ndarray:
    """``n`` diameters spread log-uniformly over [lo, hi] mm (strata + jitter, shuffled): (n,).

    The default range is LINEMOD's (ape 102 mm … driller 262 mm): a smaller object seen from the
    generator's 0.45–1.2 m rarely covers the 2000 valid pixels the training rule asks for, so it would
    be tested without ever being trained on.
    """
    edges = np.geomspace(lo, hi, n + 1)
    d = np.exp(rng.uniform(np.log(edges[:-1]), np.log(edges[1:])))
    return rng.permutation(d)


def procedural_objects(n: int, rng: np.random.Generator) -> list[tuple[str, trimesh.Trimesh]]:
    """``n`` distinct objects (kinds cycle when n exceeds their number), diverse sizes: [(kind, mesh mm)]."""
    if n < 1:
        raise ValueError("need at least one object")
    kinds = [OBJECT_KINDS[i % len(OBJECT_KINDS)] for i in rng.permutation(max(n, len(OBJECT_KINDS)))[:n]]
    return [(k, make_object(k, float(d), rng)) for k, d in zip(kinds, object_diameters(n, rng), strict=True)]


def symmetric_objects(n: int, rng: np.random.Generator) -> list[tuple[str, trimesh.Trimesh]]:
    """``n`` shape-symmetric objects, boxes and cans in turn, diverse sizes: [(kind, mesh mm)]."""
    kinds = [SYMMETRIC_KINDS[i % len(SYMMETRIC_KINDS)] for i in range(n)]
    return [(k, make_object(k, float(d), rng)) for k, d in zip(kinds, object_diameters(n, rng), strict=True)]
