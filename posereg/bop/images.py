"""Readers and writers of BOP's image files (docs/DESIGN.md §6): depth (16-bit PNG, and the float TIFF, NPY
or EXR a user's camera may give), masks and colour images. Each reader names the file and the problem."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from posereg.errors import input_error
from posereg.fsutil import atomic_write
from posereg.units import MM_PER


def read_image(path: str | Path) -> np.ndarray:
    """Read a PNG/JPG as stored (uint8/uint16), via OpenCV, preserving bit depth."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise input_error(path, "image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise input_error(path, "unreadable image")
    if img.ndim == 3:
        img = img[..., [2, 1, 0, 3][: img.shape[2]]].copy()  # BGR(A) → RGB(A), alpha stays last
    return img


def read_depth(path: str | Path, depth_scale: float = 1.0) -> np.ndarray:
    """A BOP depth image → (H, W) float32 in mm: stored value × depth_scale, as the toolkit reads it; 16-bit
    PNG or TIFF, or 32/64-bit float TIFF (ITODD-MV), where NaN and inf are missing. 0 = no measurement."""
    path = Path(path)
    img, kind = _depth_array(path)
    if img.ndim != 2:
        raise input_error(path, f"depth must be a single-channel image, got {img.shape[2]} channels")
    if img.dtype.kind == "f":
        img = np.where(np.isfinite(img), img, 0.0)
        if np.any(img < 0):
            raise input_error(path, f"depth holds negative values (min {img.min():.4g}): not a depth image")
    elif img.dtype != np.uint16:
        raise input_error(
            path, f"depth must be a 16-bit PNG or TIFF, or a float TIFF, got {img.dtype} {kind}"
        )
    if not np.any(img):
        raise input_error(path, "depth image is all zero")
    return img.astype(np.float32) * np.float32(depth_scale)


def read_colour(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A colour or grey image (8 or 16 bit) → (H, W, 3) RGB, uint8 or float32 in [0, 1]; grey is copied to
    all three channels. It must be in the depth frame: ``shape`` (H, W) is checked."""
    img = read_image(path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] not in (3, 4):
        raise input_error(path, f"colour image has {img.shape[2]} channels (expected 1, 3 or 4)")
    img = img[..., :3]
    if shape is not None and img.shape[:2] != tuple(shape):
        raise input_error(
            path,
            f"colour image is {img.shape[1]}x{img.shape[0]}, depth is {shape[1]}x{shape[0]}: it must be "
            "registered to the depth frame",
        )
    if img.dtype == np.uint16:
        return (img.astype(np.float32) / 65535.0).astype(np.float32)
    if img.dtype != np.uint8:
        raise input_error(path, f"colour image must be 8 or 16 bit, got {img.dtype}")
    return np.ascontiguousarray(img)


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Mask PNG → (H, W) bool (any non-zero value is inside); checks the size against ``shape``."""
    img = read_image(path)
    if img.ndim == 3:
        img = img[..., :3].max(axis=2)  # colour masks: any channel; an alpha channel is not the mask
    if shape is not None and img.shape[:2] != tuple(shape):
        raise input_error(path, f"mask is {img.shape[1]}x{img.shape[0]}, depth is {shape[1]}x{shape[0]}")
    return img > 0


def write_depth(path: str | Path, depth_mm: np.ndarray, depth_scale: float = 1.0) -> None:
    """Write (H, W) depth in mm as a uint16 PNG with value = depth / depth_scale (atomic)."""
    import cv2

    v = np.clip(np.round(np.nan_to_num(depth_mm) / depth_scale), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", v)
    assert ok
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write a bool mask as an 8-bit PNG (0/255), atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", (np.asarray(mask) > 0).astype(np.uint8) * 255)
    assert ok
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())


# A float depth's median below this many units is metres (no depth sensor sees 20 m), at or above
# DEPTH_MM_FROM it is mm (nothing is seen nearer than 10 cm); between, the values cannot tell.
DEPTH_METRES_BELOW, DEPTH_MM_FROM = 20.0, 100.0
_MAGIC = {b"\x89PNG": "PNG", b"II*\x00": "TIFF", b"MM\x00*": "TIFF", b"\x93NUM": "NPY", b"v/1\x01": "EXR"}


def _depth_array(path: Path) -> tuple[np.ndarray, str]:
    """The stored depth array and its format (PNG, TIFF, NPY; EXR is refused: no reader here)."""
    if not path.is_file():
        raise input_error(path, "image not found")
    with open(path, "rb") as f:
        kind = _MAGIC.get(f.read(4), "image")
    if kind == "NPY":
        try:
            a = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise input_error(path, f"unreadable NPY ({e})") from None
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim != 2 or a.dtype.kind not in "uif":
            raise input_error(path, f"depth NPY must be a 2-D array of numbers, got {a.dtype} {a.shape}")
        return a, kind
    if kind == "EXR":
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise input_error(
                path,
                "cannot read EXR: this OpenCV is built without OpenEXR and imageio has no EXR reader "
                "installed; save the depth as a 32-bit float TIFF or a .npy",
            )
        return (img if img.ndim == 2 else img[..., 0]), kind
    return read_image(path), kind


def read_depth_file(
    path: str | Path, depth_scale: float = 1.0, units: str | None = None, scale_given: bool = False
) -> tuple[np.ndarray, str, str]:
    """A depth image → ((H, W) float32 mm, its units, how they were chosen); 0, NaN and inf are missing.

    16-bit PNG or TIFF (and integer NPY): value × ``depth_scale`` in ``units`` (default mm). 32/64-bit float
    TIFF, EXR or NPY: value in ``units``; None guesses from the median (DEPTH_METRES_BELOW, DEPTH_MM_FROM)."""
    path = Path(path)
    a, kind = _depth_array(path)
    if a.ndim != 2:
        raise input_error(path, f"depth must be a single-channel image, got {a.shape[2]} channels")
    if a.dtype.kind in "ui":
        if kind != "NPY" and a.dtype != np.uint16:
            raise input_error(
                path, f"depth must be a 16-bit PNG or TIFF, or a float TIFF or NPY, got {a.dtype}"
            )
        used, how = units or "mm", "--depth-units" if units else "integer depth: value × depth scale = mm"
        depth = a.astype(np.float64) * depth_scale * MM_PER[used]
    else:
        if scale_given:
            raise input_error(
                path,
                f"--depth-scale applies to integer depth; this {kind} holds floats: "
                "give --depth-units mm|m instead",
            )
        depth = np.where(np.isfinite(a), a, 0.0).astype(np.float64)  # NaN, inf: no measurement
        if np.any(depth < 0):
            raise input_error(path, f"depth holds negative values (min {depth.min():.4g}): not a depth image")
        valid = depth[depth > 0]
        if units is not None:
            used, how = units, "--depth-units"
        elif len(valid) == 0:
            used, how = "mm", "no valid pixel"
        else:
            med = float(np.median(valid))
            if med < DEPTH_METRES_BELOW:
                used = "m"
            elif med >= DEPTH_MM_FROM:
                used = "mm"
            else:
                raise input_error(
                    path,
                    f"cannot tell metres from mm: the float depth's median is {med:.4g} (m or mm?); give "
                    "--depth-units m or --depth-units mm",
                )
            how = f"guessed from the float values (median {med:.4g}); --depth-units to choose"
        depth = depth * MM_PER[used]
    if not np.any(depth):
        raise input_error(path, "depth image is all zero")
    return depth.astype(np.float32), used, how
