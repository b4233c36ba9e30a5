"""Colour on a model's surface and its match with an image (issue: colour where depth cannot tell).

A model's albedo comes as per-vertex colours (BOP LM, LM-O, TUD-L), per-face colours, or a texture image
with UVs (BOP YCB-V, HOPE, OBJ + MTL). :class:`SurfaceColour` holds either as colours per face corner or UVs
per face corner plus the image, and gives the colour at any surface point from its triangle and barycentric
coordinates (Open3D ``RaycastingScene`` finds both for points near the surface). Colours are floats in
[0, 1], RGB.

:func:`colour_correlation` compares model colours with image colours the way a camera changes them: a gain
and an offset per channel (exposure, white balance, albedo vs. lit colour) leave a per-channel Pearson
correlation unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posereg._open3d import o3d

MIN_COLOUR_POINTS = 20  # fewer visible points on the mask: no colour evidence (correlation 0)


@dataclass(frozen=True)
class SurfaceColour:
    """The albedo of a mesh: ``corners`` (F, 3, 3) colours of each face's corners, or ``uv`` (F, 3, 2)
    texture coordinates of each face's corners with ``image`` (h, w, 3); floats in [0, 1]."""

    corners: np.ndarray | None = None  # (F, 3, 3) RGB per face corner
    uv: np.ndarray | None = None  # (F, 3, 2) per face corner, v up (OpenGL / trimesh convention)
    image: np.ndarray | None = None  # (h, w, 3) RGB texture, row 0 at the top

    def __post_init__(self) -> None:
        if (self.corners is None) == (self.uv is None or self.image is None):
            raise ValueError("a SurfaceColour holds corner colours or (uv, image), one of the two")

    def at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Colours (P, 3) at points given by their face index (P,) and barycentric weights (P, 3)."""
        face = np.asarray(face, np.int64)
        w = np.asarray(bary, np.float64)[..., None]  # (P, 3, 1)
        if self.corners is not None:
            return (self.corners[face] * w).sum(1)  # (P, 3)
        assert self.uv is not None and self.image is not None
        uv = (self.uv[face] * w).sum(1) % 1.0  # (P, 2) wrapped, as a repeating texture
        h, w_px = self.image.shape[:2]
        col = np.clip(np.rint(uv[:, 0] * (w_px - 1)), 0, w_px - 1).astype(np.int64)
        row = np.clip(np.rint((1.0 - uv[:, 1]) * (h - 1)), 0, h - 1).astype(np.int64)
        return self.image[row, col].astype(np.float64)

    def digest(self) -> str:
        """A short content hash (cache keys of anything derived from the colours)."""
        import hashlib

        h = hashlib.sha256()
        for a in (self.corners, self.uv, self.image):
            if a is not None:
                h.update(np.ascontiguousarray(a, np.float32).tobytes())
        return h.hexdigest()[:16]


def _rgb01(colours: np.ndarray) -> np.ndarray:
    """uint8 (or float) colours (..., ≥3) → float RGB (..., 3) in [0, 1]."""
    c = np.asarray(colours)
    c = c[..., :3].astype(np.float64)
    return c / 255.0 if np.asarray(colours).dtype == np.uint8 or c.max(initial=0.0) > 1.0 else c


def from_trimesh(mesh) -> SurfaceColour | None:
    """The colour a ``trimesh.Trimesh`` carries (vertex or face colours, or a texture with UVs), or None.

    A mesh whose colours are all one value (trimesh's default grey, a flat export) has no colour to match.
    """
    import trimesh

    visual = mesh.visual
    faces = np.asarray(mesh.faces, np.int64)  # (F, 3)
    if isinstance(visual, trimesh.visual.texture.TextureVisuals):
        image = _texture_image(visual.material)
        uv = getattr(visual, "uv", None)
        if image is not None and uv is not None and len(uv) == len(mesh.vertices):
            return SurfaceColour(uv=np.asarray(uv, np.float64)[faces], image=image)
        return None  # one colour for the whole mesh (a material's main colour): nothing to match
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        vc = _rgb01(visual.vertex_colors)  # (V, 3)
        if np.ptp(vc, axis=0).max() <= 0.0:
            return None
        return SurfaceColour(corners=vc[faces])
    if kind == "face":
        fc = _rgb01(visual.face_colors)  # (F, 3)
        if np.ptp(fc, axis=0).max() <= 0.0:
            return None
        return SurfaceColour(corners=np.repeat(fc[:, None], 3, axis=1))
    return None


def _texture_image(material) -> np.ndarray | None:
    """A trimesh material's texture as (h, w, 3) floats in [0, 1] (simple or PBR material), or None."""
    img = getattr(material, "image", None)
    if img is None:
        img = getattr(material, "baseColorTexture", None)
    if img is None:
        return None
    arr = np.asarray(img.convert("RGB") if hasattr(img, "convert") else img)
    if arr.ndim != 3 or arr.shape[0] == 0 or arr.shape[1] == 0 or np.ptp(arr) == 0:
        return None  # no image, or one colour (trimesh's stand-in for a texture file it could not find)
    return _rgb01(arr).astype(np.float32)


def colours_at(
    vertices: np.ndarray, faces: np.ndarray, colour: SurfaceColour, points: np.ndarray
) -> np.ndarray:
    """The model's colour (P, 3) at the surface point nearest each of ``points`` (P, 3) (model frame, mm),
    found with Open3D's RaycastingScene (triangle and barycentric coordinates of the closest point)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
    )
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    face = ans["primitive_ids"].numpy().astype(np.int64)  # (P,)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)  # (P, 2): weights of corners 1 and 2
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)  # (P, 3)
    return colour.at(face, bary)


CHROMA_EPS = 0.05  # added to r + g + b before dividing: near-black pixels carry no reliable chromaticity


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """RGB (..., 3) in [0, 1] → chromaticity (..., 3): each channel over r + g + b (+ CHROMA_EPS).

    Shading, exposure and the light's brightness scale the three channels alike, which this divides out;
    what is left is the print's hue. A scanned albedo keeps the scanner's shading baked in, so matching raw
    colour would match lighting (a bright top face) as much as print.

    >>> chromaticity(np.array([0.2, 0.1, 0.1])).round(3).tolist()
    [0.444, 0.222, 0.222]
    """
    rgb = np.asarray(rgb)
    return rgb / (rgb.sum(-1, keepdims=True) + CHROMA_EPS)


LUMA_EPS = 0.02  # added to the luminance before its log: near-black pixels vary by sensor noise alone


def log_luminance(rgb: np.ndarray) -> np.ndarray:
    """RGB (..., 3) in [0, 1] → log(mean of the channels + LUMA_EPS) (..., 1).

    Shading and exposure scale luminance, which a log makes an offset that a per-channel correlation
    cancels where it is even across the object; what varies is albedo contrast (a black cap on a white
    body), the print that chromaticity drops on an achromatic object.
    """
    rgb = np.asarray(rgb)
    return np.log(rgb.mean(-1, keepdims=True) + LUMA_EPS)


def print_spread(colours: np.ndarray) -> tuple[float, float]:
    """How much print a model's sample colours (S, 3) in [0, 1] carry: the std over the samples of their
    chromaticity (mean of the channels) and of their log luminance."""
    c = np.asarray(colours, np.float64)
    return float(chromaticity(c).std(0).mean()), float(log_luminance(c).std())


def colour_correlation(
    model: np.ndarray, image: np.ndarray, weights: np.ndarray, std_floor: float = 0.1
) -> np.ndarray:
    """Per pose, the mean over R, G, B of the weighted Pearson correlation between model colours and the
    image colours they land on. model (S, 3), image (H, S, 3), weights (H, S) ≥ 0 (0: not counted) → (H,)
    in [−1, 1]; 0 where fewer than MIN_COLOUR_POINTS count.

    A gain and offset per channel cancel, so the model's albedo may be darker and of another white balance
    than the camera's image. A channel the model barely varies in is shrunk towards 0 (its std floored at
    ``std_floor``): a one-colour object gives little evidence either way.

    >>> m = np.random.default_rng(0).random((50, 3))
    >>> float(colour_correlation(m, (0.5 * m + 0.1)[None], np.ones((1, 50)))[0]) > 0.99
    True
    """
    w = np.asarray(weights, np.float64)  # (H, S)
    h, s = np.nonzero(w)  # (Q,) each, h ascending
    return pooled_correlation(np.asarray(model)[s], np.asarray(image)[h, s], h, len(w), w[h, s], std_floor)


def pooled_correlation(
    model: np.ndarray,
    image: np.ndarray,
    pose: np.ndarray,
    n_poses: int,
    weights: np.ndarray | None = None,
    std_floor: float = 0.1,
) -> np.ndarray:
    """:func:`colour_correlation` of Q (model, image) colour pairs (Q, C) each, pooled per pose: ``pose``
    (Q,) ascending indices in [0, n_poses) → (n_poses,). Why: only the samples that land on the mask are
    compared, a fraction of the poses × samples grid, so they are gathered once instead of masked."""
    m, i = np.asarray(model, np.float64), np.asarray(image, np.float64)  # (Q, C)
    C = m.shape[1]
    terms = np.empty((len(m), 1 + 5 * C))  # (Q, 1 + 5C): 1, m, i, m², i², m·i, each weighted
    terms[:, 0] = 1.0
    terms[:, 1 : 1 + C], terms[:, 1 + C : 1 + 2 * C] = m, i
    np.multiply(m, m, out=terms[:, 1 + 2 * C : 1 + 3 * C])
    np.multiply(i, i, out=terms[:, 1 + 3 * C : 1 + 4 * C])
    np.multiply(m, i, out=terms[:, 1 + 4 * C :])
    if weights is not None:
        terms *= np.asarray(weights, np.float64)[:, None]
    first = np.searchsorted(pose, np.arange(n_poses + 1))  # (n_poses + 1,) each pose's first pair
    has = first[1:] > first[:-1]  # (n_poses,) a pose with any pair
    per = np.zeros((n_poses, 1 + 5 * C))  # weighted sums per pose
    if has.any():
        per[has] = np.add.reduceat(terms, first[:-1][has], axis=0)  # the non-empty runs, in order
    n = per[:, 0]
    mu_m, mu_i, mm, ii, mi = np.split(per[:, 1:] / np.maximum(n, 1e-12)[:, None], 5, axis=1)  # (n_poses, C)
    std_m = np.sqrt(np.maximum(mm - mu_m**2, 0.0))
    std_i = np.sqrt(np.maximum(ii - mu_i**2, 0.0))
    r = (mi - mu_m * mu_i) / (np.maximum(std_m, std_floor) * std_i + 1e-12)  # (n_poses, C)
    return np.where(n >= MIN_COLOUR_POINTS, np.clip(r, -1.0, 1.0).mean(1), 0.0)
