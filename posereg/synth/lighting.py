"""The synthetic RGB camera: Lambertian shading under one light plus ambient, then an exposure model.

Per pixel: albedo (sRGB in [0, 1], linearised with γ = 2.2) × (ambient + (1 − ambient)·max(0, n·l)) ×
exposure gain × per-channel white-balance gain, re-encoded with 1/γ, plus Gaussian sensor noise, then
clipped and quantised to uint8. Each image draws its light and camera settings (:func:`sample_lighting`),
so colour matches a model's only up to a per-image gain per channel and the shading, as in real frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GAMMA", "Lighting", "sample_lighting", "shade"]

GAMMA = 2.2


@dataclass(frozen=True)
class Lighting:
    """One image's light and camera settings."""

    light: np.ndarray  # (3,) unit vector towards the light, camera frame
    ambient: float  # share of the light that reaches every surface, in [0, 1]
    gain: float  # exposure: scales linear radiance
    white_balance: np.ndarray  # (3,) per-channel gains (R, G, B) on linear radiance
    noise: float  # sensor noise std on the [0, 1] output scale


def sample_lighting(rng: np.random.Generator, R_w2c: np.ndarray) -> Lighting:
    """A light 20–85° above the table (world z up) at a random azimuth, ambient 0.2–0.45, exposure gain
    0.75–1.3 (log-uniform), white balance 0.85–1.15 per channel, noise std 0.4–1.2 % of full scale."""
    az, el = rng.uniform(0.0, 2 * np.pi), np.radians(rng.uniform(20.0, 85.0))
    to_light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # (3,) world
    return Lighting(
        light=np.asarray(R_w2c, np.float64) @ to_light,
        ambient=float(rng.uniform(0.2, 0.45)),
        gain=float(np.exp(rng.uniform(np.log(0.75), np.log(1.3)))),
        white_balance=rng.uniform(0.85, 1.15, 3),
        noise=float(rng.uniform(0.004, 0.012)),
    )


def shade(
    albedo: np.ndarray,
    normals: np.ndarray,
    rays: np.ndarray,
    lighting: Lighting,
    rng: np.random.Generator | None,
) -> np.ndarray:
    """The RGB image (H, W, 3) uint8 of surfaces with sRGB albedo (H, W, 3) in [0, 1] and camera-frame
    normals (H, W, 3) (either winding: each is turned towards its viewing ray rays (H, W, 3)); rng None:
    no sensor noise. Pixels without a surface should carry their background's albedo and a zero normal
    (ambient light only)."""
    n = np.asarray(normals, np.float32)  # (H, W, 3)
    facing = np.where(np.einsum("hwc,hwc->hw", n, rays) > 0, -1.0, 1.0)  # (H, W): towards the camera
    cos = np.clip(np.einsum("hwc,c->hw", n, lighting.light.astype(np.float32)) * facing, 0.0, None)  # (H, W)
    light = lighting.ambient + (1.0 - lighting.ambient) * cos  # (H, W)
    # (albedo^γ · light · gain · wb)^(1/γ) = albedo · (light · gain)^(1/γ) · wb^(1/γ): one power per pixel
    scale = ((light * lighting.gain) ** (1.0 / GAMMA)).astype(np.float32)  # (H, W)
    wb = (lighting.white_balance ** (1.0 / GAMMA)).astype(np.float32)  # (3,)
    out = np.clip(np.asarray(albedo, np.float32), 0.0, 1.0) * scale[..., None] * wb  # (H, W, 3)
    if rng is not None:
        out += lighting.noise * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
