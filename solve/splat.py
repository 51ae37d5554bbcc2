"""Pixel → texel splatting: the sparse footprint of each photo pixel on the albedo texture.

Each photo pixel is sampled by S×S sub-pixel camera rays (:mod:`solve.raycast`); every ray
that hits a front face lands at a texture coordinate, and its share of the pixel is spread
over the texels the renderer's texture lookup would read there — the adjoint of the lookup:

- ``"nearest"`` — the texel that *covers* the uv (docs/conventions.md, "Textures"), weight 1;
- ``"bilinear"`` — the 4 texels around it with bilinear weights, clamped at the border
  exactly as Mitsuba's ``bitmap`` with ``wrap_mode="clamp"`` (so gutter texels that a
  bilinear lookup blends in are updated too).

Assigning texels by pixel centres alone would leave grazing and sub-pixel texels rendered but
never updated (docs/conventions.md, "Mitsuba 3.9"); the sub-pixel rays give each texel its share.

The result is a :class:`Footprint`: coalesced (pixel, texel, weight) triplets, computed once
per photo and reused every iteration (the geometry does not depend on the albedo). Sums over
it are ``np.bincount`` calls — no per-pixel Python loops — accumulated in float64.

Public objects
--------------
- :func:`texel_kernel` — (uv) → texel indices and weights
- :class:`Footprint`, :func:`build_footprint`
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def texel_kernel(uv: np.ndarray, width: int, height: int, filter_type: str = "nearest"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Texels read by a texture lookup at Mitsuba-internal uv (as ``si.uv``).

    Parameters
    ----------
    uv : (N, 2) float
        Internal uv: (0, 0) is the corner of texture row 0 (docs/conventions.md,
        "Mitsuba 3.9"); texel (i, j) has its centre at ((j+.5)/W, (i+.5)/H).
    width, height : int
        Texture size.
    filter_type : {"nearest", "bilinear"}

    Returns
    -------
    index : (N, K) int64 flat texel index ``i·W + j`` (K = 1 or 4)
    weight : (N, K) float64, rows sum to 1
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if filter_type == "nearest":
        j = np.clip(np.floor(uv[:, 0] * width), 0, width - 1).astype(np.int64)
        i = np.clip(np.floor(uv[:, 1] * height), 0, height - 1).astype(np.int64)
        return (i * width + j)[:, None], np.ones((len(uv), 1))
    if filter_type != "bilinear":
        raise ValueError(f"filter_type must be 'nearest' or 'bilinear', got {filter_type!r}")
    x = uv[:, 0] * width - 0.5
    y = uv[:, 1] * height - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xs = (np.clip(x0, 0, width - 1), np.clip(x0 + 1, 0, width - 1))
    ys = (np.clip(y0, 0, height - 1), np.clip(y0 + 1, 0, height - 1))
    idx = np.stack([ys[0] * width + xs[0], ys[0] * width + xs[1],
                    ys[1] * width + xs[0], ys[1] * width + xs[1]], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return idx, w


@dataclass(frozen=True)
class Footprint:
    """Coalesced pixel → texel weights of one photo.

    Attributes
    ----------
    pixel : (M,) int64 flat photo pixel index (row-major)
    texel : (M,) int64 flat texel index
    weight : (M,) float64 — Σ over the pixel's sub-rays of (ray weight × kernel weight) / S²
    n_texels : int
    """

    pixel: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    n_texels: int

    def texel_sum(self, pixel_values: np.ndarray, entry_scale: np.ndarray | None = None) -> np.ndarray:
        """Σ_entries weight · scale · value[pixel] per texel.

        Parameters
        ----------
        pixel_values : (P,) or (P, C) array indexed by flat pixel
        entry_scale : (M,) optional extra factor per entry (e.g. per-iteration validity)

        Returns
        -------
        (n_texels,) or (n_texels, C) float64
        """
        w = self.weight if entry_scale is None else self.weight * entry_scale
        v = np.asarray(pixel_values)
        if v.ndim == 1:
            return np.bincount(self.texel, weights=w * v[self.pixel], minlength=self.n_texels)
        vals = v[self.pixel]
        return np.stack([np.bincount(self.texel, weights=w * vals[:, c], minlength=self.n_texels)
                         for c in range(v.shape[1])], axis=1)

    def texel_weight(self, entry_scale: np.ndarray | None = None) -> np.ndarray:
        w = self.weight if entry_scale is None else self.weight * entry_scale
        return np.bincount(self.texel, weights=w, minlength=self.n_texels)


def build_footprint(pixel: np.ndarray, uv: np.ndarray, ray_weight: np.ndarray, width: int,
                    height: int, filter_type: str = "nearest", rays_per_pixel: int = 1) -> Footprint:
    """Splat weighted sub-pixel rays into a coalesced :class:`Footprint`.

    Parameters
    ----------
    pixel : (N,) int flat photo pixel index of each ray
    uv : (N, 2) internal uv of each ray's hit
    ray_weight : (N,) float, ≥ 0 (zero-weight rays are dropped)
    width, height : texture size
    filter_type : the renderer's texture filter (the splat is its adjoint)
    rays_per_pixel : S², so a pixel fully seen with weight 1 sums to 1
    """
    keep = ray_weight > 0
    pixel = np.asarray(pixel, dtype=np.int64)[keep]
    w = np.asarray(ray_weight, dtype=np.float64)[keep] / rays_per_pixel
    idx, kw = texel_kernel(np.asarray(uv)[keep], width, height, filter_type)
    pix = np.repeat(pixel, idx.shape[1])
    tex = idx.ravel()
    ww = (kw * w[:, None]).ravel()
    n_tex = width * height
    if len(pix) == 0:
        e = np.zeros(0, dtype=np.int64)
        return Footprint(e, e, np.zeros(0), n_tex)
    # coalesce duplicate (pixel, texel) pairs: several sub-rays of a pixel often share a texel
    key = pix * n_tex + tex
    uniq, inv = np.unique(key, return_inverse=True)
    wsum = np.bincount(inv, weights=ww)
    nz = wsum > 0
    return Footprint((uniq // n_tex)[nz], (uniq % n_tex)[nz], wsum[nz], n_tex)
