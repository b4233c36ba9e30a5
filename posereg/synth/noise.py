"""A structured-light depth-sensor noise model (Kinect v1 / PrimeSense-like) for rendered depth.

Why: the renderer gives perfect depth, and a network trained on it meets noise, holes and ragged borders at
test time. :func:`apply_sensor_noise` turns rendered depth (H, W) mm into sensor-like depth, the effects in
the order a sensor produces them: lateral jitter; missing pixels decided on the geometry before measurement
noise (projector shadow, edge dropout, grazing angles, random holes, range); axial noise (Nguyen, Izadi,
Lovell, 3DIMPVT 2012); disparity quantisation. :func:`misalign_mask` is for ``mask_visib/`` only (``mask/``
stays exact). Each effect is a pure function of the image and its parameters, its formula in its docstring
(all in one table: docs/SYNTH.md, "Depth-sensor model"). Pixel (u, v) is centred at image coordinates (u, v),
as K in BOP/OpenCV, and so is the viewing ray for θ. Lengths mm, angles radians unless named ``_deg``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "SensorNoise",
    "incidence_angle",
    "lateral_jitter",
    "axial_sigma_mm",
    "add_axial_noise",
    "quantise_disparity",
    "projector_shadow",
    "edge_dropout",
    "grazing_dropout",
    "random_holes",
    "misalign_mask",
    "apply_sensor_noise",
]


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of the noise model (defaults: Kinect v1 / PrimeSense Carmine at VGA)."""

    baseline_mm: float = 75.0  # projector–camera baseline b (sign: + = projector on the camera's +x side)
    disparity_step_px: float = 1.0 / 8.0  # disparity quantisation (Kinect: 1/8 px sub-pixel)
    lateral_corr_px: float = 1.5  # correlation length (Gaussian σ) of the lateral displacement field
    lateral_scale: float = 1.0  # multiplies Nguyen's σ_L(θ)
    axial_scale: float = 1.0  # multiplies Nguyen's σ_z(z, θ)
    edge_jump_mm: float = 10.0  # a 3×3 depth range above max(edge_jump_mm, edge_jump_rel·z) is an edge
    edge_jump_rel: float = 0.02
    edge_drop_prob: float = 0.5
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 85.0
    holes_per_image: float = 4.0  # Poisson mean of elliptic holes
    hole_radius_px: tuple[float, float] = (2.0, 9.0)  # semi-axis range
    z_range_mm: tuple[float, float] = (350.0, 4000.0)  # measurable depth range
    mask_shift_px: int = 2  # |dx|, |dy| ≤ mask_shift_px for mask_visib
    mask_morph_px: int = 1  # erode or dilate mask_visib by ≤ this radius


@functools.lru_cache(maxsize=8)
def _rays_cached(k: tuple[float, ...], H: int, W: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - k[2]) / k[0], (v - k[5]) / k[4], np.ones_like(u)], axis=-1)  # (H, W, 3)
    d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
    d.flags.writeable = False
    return d


def _pixel_rays(K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Unit viewing rays through the pixel centres (u, v): (H, W, 3), cached per camera."""
    return _rays_cached(tuple(float(v) for v in np.asarray(K).ravel()), int(shape[0]), int(shape[1]))


def incidence_angle(normals: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angle θ ∈ [0, π/2] between each surface normal (H, W, 3), camera frame, and its viewing ray: (H, W).

    The sign of the normal is ignored (mesh winding varies between models); pixels with a zero normal
    (no hit) get θ = 0.
    """
    n = np.asarray(normals, dtype=np.float32)  # (H, W, 3)
    c = np.abs(np.einsum("hwc,hwc->hw", n, _pixel_rays(K, n.shape[:2])))  # (H, W)
    c = np.where(np.einsum("hwc,hwc->hw", n, n) > 0, c, 1.0)
    return np.arccos(np.clip(c, 0.0, 1.0)).astype(np.float32)


def lateral_jitter(
    depth: np.ndarray,
    theta: np.ndarray,
    rng: np.random.Generator,
    corr_px: float = 1.5,
    scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample depth (H, W) and θ (H, W) along a smooth random displacement field (nearest neighbour).

    Field: white noise blurred with a Gaussian of σ = ``corr_px`` and renormalised to unit std, then
    scaled per pixel by σ_L(θ) = 0.8 + 0.035·θ/(π/2 − θ) px (Nguyen et al. 2012) × ``scale``. Nearest
    neighbour, so borders turn ragged without inventing "flying" depths between surfaces.
    """
    H, W = depth.shape
    th = np.clip(theta, 0.0, np.radians(85.0))
    sigma = scale * (0.8 + 0.035 * th / (np.pi / 2 - th))  # (H, W) px
    field = rng.standard_normal((2, H, W)).astype(np.float32)  # (2, H, W): dx, dy
    for i in range(2):
        field[i] = cv2.GaussianBlur(field[i], (0, 0), corr_px)
        field[i] /= max(float(field[i].std()), 1e-6)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mx = (u + field[0] * sigma).astype(np.float32)  # (H, W) source column
    my = (v + field[1] * sigma).astype(np.float32)  # (H, W) source row
    out_d = cv2.remap(depth.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    out_t = cv2.remap(theta.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return out_d, out_t


def axial_sigma_mm(z_mm: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
    """Nguyen et al. (2012) axial noise σ_z(z, θ) = 1.2 + 1.9(z−0.4)² + 0.1/√z·θ²/(π/2−θ)² mm, z in m."""
    z = np.maximum(np.asarray(z_mm, dtype=np.float64) * 1e-3, 1e-3)
    th = np.clip(np.asarray(theta, dtype=np.float64), 0.0, np.radians(85.0))
    return 1.2 + 1.9 * (z - 0.4) ** 2 + 0.1 / np.sqrt(z) * th**2 / (np.pi / 2 - th) ** 2


def add_axial_noise(
    depth: np.ndarray, theta: np.ndarray, rng: np.random.Generator, scale: float = 1.0
) -> np.ndarray:
    """depth + N(0, (scale·σ_z(z, θ))²) on measured pixels (depth > 0); misses stay 0: (H, W)."""
    noise = rng.standard_normal(depth.shape) * scale * axial_sigma_mm(depth, theta)  # (H, W)
    return np.where(depth > 0, depth + noise, 0.0).astype(np.float32)


def quantise_disparity(
    depth: np.ndarray, fx: float, baseline_mm: float = 75.0, step_px: float = 0.125
) -> np.ndarray:
    """Round the disparity d = fx·b/z to multiples of ``step_px`` and convert back: (H, W) mm.

    The sensor measures disparity in sub-pixel steps (Kinect: 1/8 px), so depth comes in steps
    Δz ≈ z²·step/(f·b) that grow with the square of the distance.
    """
    fb = fx * abs(baseline_mm)
    d = np.where(depth > 0, fb / np.maximum(depth, 1e-3), 0.0)
    dq = np.round(d / step_px) * step_px
    return np.where(dq > 0, fb / np.maximum(dq, 1e-9), 0.0).astype(np.float32)


def projector_shadow(depth: np.ndarray, fx: float, baseline_mm: float = 75.0) -> np.ndarray:
    """Pixels the projector cannot illuminate (occluded from its viewpoint): (H, W) bool.

    With the projector at +b on the x axis, camera column u of a point at depth z sees projector column
    u_p = u − f·b/z. A point is shadowed when a pixel to its right reaches a projector column ≤ its own
    (something in front along the projector ray): a right-to-left running minimum per row. The band opened
    beside a foreground edge is f·b·(1/z_front − 1/z_back) px wide, on the left of objects for b > 0.
    """
    H, W = depth.shape
    u = np.arange(W, dtype=np.float64)[None, :]  # (1, W)
    valid = depth > 0
    disp = np.where(valid, fx * abs(baseline_mm) / np.maximum(depth, 1e-3), 0.0)  # (H, W) px
    if baseline_mm < 0:  # projector on the -x side: mirror the scan
        disp, valid = disp[:, ::-1], valid[:, ::-1]
    up = u - disp  # (H, W) projector column; misses count as infinitely far (u_p = u)
    run_min = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]  # min over columns ≥ u
    right_min = np.concatenate([run_min[:, 1:], np.full((H, 1), np.inf)], axis=1)  # min over columns > u
    shadow = valid & (up > right_min + 1e-6)
    return shadow[:, ::-1] if baseline_mm < 0 else shadow


def edge_dropout(
    depth: np.ndarray,
    rng: np.random.Generator,
    jump_mm: float = 10.0,
    jump_rel: float = 0.02,
    prob: float = 0.5,
) -> np.ndarray:
    """Measured pixels next to a depth discontinuity, each dropped with probability ``prob``: (H, W) bool.

    A pixel is at an edge when the depth range of its 3×3 neighbourhood (misses count as far) exceeds
    max(jump_mm, jump_rel·z).
    """
    valid = depth > 0
    far = np.where(valid, depth, 1e6).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    span = cv2.dilate(far, k) - cv2.erode(far, k)  # (H, W)
    edge = valid & (span > np.maximum(jump_mm, jump_rel * depth))
    return edge & (rng.random(depth.shape) < prob)


def grazing_dropout(
    theta: np.ndarray, rng: np.random.Generator, start_deg: float = 70.0, end_deg: float = 85.0
) -> np.ndarray:
    """Drop pixels seen at grazing angles: probability 0 at ``start_deg``, 1 at ``end_deg``: (H, W) bool."""
    p = np.clip((np.degrees(theta) - start_deg) / max(end_deg - start_deg, 1e-6), 0.0, 1.0)
    return rng.random(theta.shape) < p


def random_holes(
    shape: tuple[int, int],
    rng: np.random.Generator,
    rate: float = 4.0,
    radius_px: tuple[float, float] = (2.0, 9.0),
) -> np.ndarray:
    """Poisson(``rate``) filled ellipses, uniform centres, semi-axes uniform in ``radius_px``: (H, W) bool.

    They stand for the absorbing, specular or dark patches a structured-light sensor cannot measure.
    """
    H, W = shape
    img = np.zeros((H, W), np.uint8)
    for _ in range(int(rng.poisson(rate))):
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        a, b = rng.uniform(*radius_px, size=2)
        ang = rng.uniform(0, 180)
        cv2.ellipse(
            img, (int(cx), int(cy)), (max(int(round(a)), 1), max(int(round(b)), 1)), ang, 0, 360, 1, -1
        )
    return img > 0


def misalign_mask(
    mask: np.ndarray, rng: np.random.Generator, shift_px: int = 2, morph_px: int = 1
) -> np.ndarray:
    """Shift a mask (H, W) by |dx|, |dy| ≤ ``shift_px``, then erode/dilate by ≤ ``morph_px``: (H, W) bool.

    Annotated masks of real datasets sit a few pixels off the depth edges; this reproduces that.
    """
    m = np.asarray(mask, dtype=np.uint8)
    H, W = m.shape
    dx, dy = (int(v) for v in rng.integers(-shift_px, shift_px + 1, size=2))
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    m = cv2.warpAffine(m, M, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)
    r = int(rng.integers(-morph_px, morph_px + 1))
    if r != 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(r) + 1, 2 * abs(r) + 1))
        m = cv2.dilate(m, k) if r > 0 else cv2.erode(m, k)
    return m > 0


def apply_sensor_noise(
    depth: np.ndarray,
    normals: np.ndarray,
    K: np.ndarray,
    rng: np.random.Generator,
    params: SensorNoise = SensorNoise(),
) -> np.ndarray:
    """Rendered depth (H, W) mm + camera-frame normals (H, W, 3) → sensor-like depth (H, W) mm (0: none)."""
    p = params
    K = np.asarray(K, dtype=np.float64)
    fx = float(K[0, 0])
    theta = incidence_angle(normals, K)  # (H, W)
    depth, theta = lateral_jitter(depth, theta, rng, p.lateral_corr_px, p.lateral_scale)
    missing = (
        projector_shadow(depth, fx, p.baseline_mm)
        | edge_dropout(depth, rng, p.edge_jump_mm, p.edge_jump_rel, p.edge_drop_prob)
        | grazing_dropout(theta, rng, p.grazing_start_deg, p.grazing_end_deg)
        | random_holes(depth.shape, rng, p.holes_per_image, p.hole_radius_px)
        | (depth < p.z_range_mm[0])
        | (depth > p.z_range_mm[1])
    )  # (H, W) bool
    z = add_axial_noise(depth, theta, rng, p.axial_scale)
    z = quantise_disparity(z, fx, p.baseline_mm, p.disparity_step_px)
    return np.where(missing, 0.0, z).astype(np.float32)
