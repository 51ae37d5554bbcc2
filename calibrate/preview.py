"""Previews of HDR images for people: tonemapping to 8-bit sRGB and PNG writing.

Previews are for looking at, never for measuring: the linear EXR is the data.

Public objects
--------------
:func:`tonemap` (exposure from a percentile, then the sRGB transfer curve), :func:`write_png`
(atomic), :func:`false_colour` (a scalar map → a colour-mapped image with a known range).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from calibrate.color import luminance
from rigs.atomic import atomic_write_bytes


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function on [0, 1] linear values."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tonemap(rgb: np.ndarray, *, exposure: float | None = None, percentile: float = 99.0,
            white: float = 1.0, mask: np.ndarray | None = None) -> np.ndarray:
    """Linear HDR (H, W, 3) → 8-bit sRGB (H, W, 3) uint8.

    Parameters
    ----------
    exposure : float, optional
        Multiplier applied before encoding; by default the ``percentile`` of the luminance
        (over ``mask`` when given) maps to ``white``.
    """
    a = np.nan_to_num(np.asarray(rgb, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if exposure is None:
        lum = luminance(a)
        vals = lum[mask.astype(bool)] if mask is not None else lum.ravel()
        vals = vals[vals > 0]
        ref = float(np.percentile(vals, percentile)) if vals.size else 1.0
        exposure = white / ref if ref > 0 else 1.0
    return (srgb_encode(a * exposure) * 255.0 + 0.5).astype(np.uint8)


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an 8-bit RGB (or grey) image as PNG, atomically."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"write_png: expected uint8, got {img.dtype}")
    if img.ndim == 3:
        img = img[..., ::-1]  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())
    return Path(path)


def false_colour(values: np.ndarray, *, vmin: float, vmax: float, cmap: str = "magma",
                 invalid: tuple[int, int, int] = (60, 60, 60)) -> np.ndarray:
    """A scalar map (H, W) → uint8 (H, W, 3) through a matplotlib colormap; NaN → ``invalid``."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=np.float64)
    t = np.clip((v - vmin) / (vmax - vmin), 0, 1)
    rgb = (colormaps[cmap](np.nan_to_num(t))[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[~np.isfinite(v)] = invalid
    return rgb
