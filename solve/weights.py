"""Per-ray weights of the reflectance update (Debevec et al. 2004, §4).

A photo pixel's ratio P/R is trusted in proportion to

    w = cos(view angle) × f_occ × f_shadow × valid

- **cos(view angle)** — grazing views see a texel through few, stretched pixels, and small
  pose errors move them most.
- **f_occ** — falloff near *occlusion boundaries*: depth discontinuities (a neighbouring ray
  hits a different surface, or nothing) and sharp creases. There, a photo misregistered by a
  pixel mixes two surfaces, so its ratio is wrong; the falloff is
  ``clip(d / occlusion_px, 0, 1)`` with d the distance (photo pixels) to the nearest boundary.
- **f_shadow** — the same falloff near *shadow boundaries*: edges of the sun-visibility mask
  (shadow rays toward the sun, :mod:`solve.raycast`), where a sunlit/shadowed contrast of
  10–100× turns a sub-pixel misregistration into a large ratio error.
- **valid** — the photo pixel is finite, not clipped (the EXR's ``clipped`` channel and/or a
  clip level), inside the mask; per iteration also the rendered pixel is above a noise floor
  (:func:`render_valid`).

Boundaries are found on the S×-resolution sub-ray grid; a neighbour pair is a boundary when
the hit/miss state differs or when one hit point lies off the other's tangent plane:
``max(|n_a·Δp|, |n_b·Δp|) / |Δp| > crease_sin`` (exact zero on a plane whatever the jitter; a
jump or a crease sharper than asin(crease_sin) exceeds it).

Public objects
--------------
- :class:`WeightSettings`, :func:`ray_weights`, :func:`photo_valid`, :func:`render_valid`
- :func:`occlusion_boundaries`, :func:`shadow_boundaries`, :func:`boundary_falloff`

References
----------
Debevec, P., Tchou, C., Gardner, A., Hawkins, T., Poullis, C., Stumpfel, J., Jones, A.,
Yun, N., Einarsson, P., Lundgren, T., Fajardo, M., Martinez, P. (2004). Estimating surface
reflectance properties of a complex scene under captured natural illumination. USC ICT
Technical Report ICT-TR-06.2004.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.color import REC709_LUMINANCE
from solve.raycast import RayHits, grid_neighbours


@dataclass(frozen=True)
class WeightSettings:
    """Weighting parameters (photo pixels unless stated).

    occlusion_px, shadow_px : falloff widths; 0 disables that falloff
    crease_sin : planarity threshold of the occlusion-boundary test (0.5 ≈ 30° creases)
    use_cos : multiply by cos(view angle)
    noise_floor : a rendered pixel below ``noise_floor`` × its photo's 99th-percentile
        luminance is invalid for that iteration
    clip_level : photo values ≥ this (any channel) are clipped; None: only the EXR's
        ``clipped`` channel
    """

    occlusion_px: float = 2.0
    shadow_px: float = 2.0
    crease_sin: float = 0.5
    use_cos: bool = True
    noise_floor: float = 2e-3
    clip_level: float | None = None


def occlusion_boundaries(hits: RayHits, crease_sin: float = 0.5) -> np.ndarray:
    """(H·S, W·S) bool: sub-rays next to a depth discontinuity, a silhouette or a crease."""
    front = hits.front
    # float32 like the rays: neighbouring hit coordinates differ by less than 2× (Sterbenz),
    # so Δp is exact; only the dot products round (1e-7 of a test against crease_sin)
    p, n = hits.position, hits.normal
    edge = np.zeros_like(front)
    for a, b in grid_neighbours():
        fa, fb = front[a], front[b]
        dp = p[b] - p[a]
        dl = np.sqrt(np.einsum("...k,...k->...", dp, dp))
        # off / |Δp| > crease_sin without the division (|Δp| = 0: no crease)
        off = np.maximum(np.abs(np.einsum("...k,...k->...", n[a], dp)),
                         np.abs(np.einsum("...k,...k->...", n[b], dp)))
        e = (fa != fb) | (fa & fb & (off > crease_sin * dl) & (dl > 0))
        edge[a] |= e
        edge[b] |= e
    return edge


def shadow_boundaries(hits: RayHits) -> np.ndarray | None:
    """(H·S, W·S) bool: sub-rays next to a sun-visibility change (None without a sun)."""
    if hits.sun_lit is None:
        return None
    lit, front = hits.sun_lit, hits.front
    edge = np.zeros_like(front)
    for a, b in grid_neighbours():
        e = front[a] & front[b] & (lit[a] != lit[b])
        edge[a] |= e
        edge[b] |= e
    return edge


def boundary_falloff(edge: np.ndarray | None, rays_per_axis: int, width_px: float) -> np.ndarray:
    """clip(d / width_px, 0, 1), d the distance (photo pixels) to the nearest edge sub-ray."""
    if edge is None or width_px <= 0 or not edge.any():
        shape = edge.shape if edge is not None else (1, 1)
        return np.ones(shape, dtype=np.float32)
    import cv2

    src = np.where(edge, 0, 255).astype(np.uint8)
    d = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.clip(d / (rays_per_axis * width_px), 0.0, 1.0).astype(np.float32)


def photo_valid(image: np.ndarray, mask: np.ndarray | None, clipped: np.ndarray | None,
                clip_level: float | None) -> np.ndarray:
    """(H, W) bool: finite, not clipped, inside the mask."""
    ok = np.all(np.isfinite(image), axis=-1)
    if clipped is not None:
        ok &= ~clipped
    if clip_level is not None:
        ok &= ~np.any(image >= clip_level, axis=-1)
    if mask is not None:
        ok &= mask
    return ok


def render_valid(render_flat: np.ndarray, pixels_seen: np.ndarray, noise_floor: float) -> np.ndarray:
    """(P,) bool: the rendered pixel is finite, positive in every channel and its luminance
    is above ``noise_floor`` × the 99th percentile over the pixels that see the mesh."""
    r = np.asarray(render_flat, dtype=np.float64)
    ok = np.all(np.isfinite(r), axis=1) & np.all(r > 0, axis=1)
    lum = r @ REC709_LUMINANCE
    seen = pixels_seen & ok
    if not seen.any():
        return ok & False
    ref = np.percentile(lum[seen], 99)
    return ok & (lum > noise_floor * ref)


def ray_weights(hits: RayHits, settings: WeightSettings, pixel_ok: np.ndarray | None = None,
                falloff: bool = True) -> tuple[np.ndarray, dict]:
    """(H·S, W·S) float64 weight of every sub-ray, and the maps that made it.

    Parameters
    ----------
    hits : the photo's geometry pass
    settings : WeightSettings
    pixel_ok : (H, W) bool photo validity (:func:`photo_valid`), or None
    falloff : apply the boundary falloffs (False: cos × valid only — for comparisons)

    Returns
    -------
    weight : (H·S, W·S) float64 (0 on misses and back faces)
    maps : dict with "occlusion_edge", "shadow_edge", "f_occ", "f_shadow" (sub-ray grids)
    """
    S = hits.rays_per_axis
    w = hits.front.astype(np.float64)
    if settings.use_cos:
        w *= hits.cos_view
    occ = occlusion_boundaries(hits, settings.crease_sin)
    sh = shadow_boundaries(hits)
    f_occ = boundary_falloff(occ, S, settings.occlusion_px) if falloff else np.ones_like(w)
    f_sh = boundary_falloff(sh, S, settings.shadow_px) if falloff and sh is not None else np.ones_like(w)
    if f_occ.shape != w.shape:
        f_occ = np.ones_like(w)
    if f_sh.shape != w.shape:
        f_sh = np.ones_like(w)
    w *= f_occ  # in place: no full-grid temporaries
    w *= f_sh
    if pixel_ok is not None:
        h, wd = pixel_ok.shape
        w.reshape(h, S, wd, S)[...] *= pixel_ok[:, None, :, None]
    return w, {"occlusion_edge": occ, "shadow_edge": sh, "f_occ": f_occ, "f_shadow": f_sh}
