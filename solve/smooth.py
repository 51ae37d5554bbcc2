"""Which texels are neighbours *on the surface* — for the smoothness prior of the "ls" update.

A texel seen by a sliver of one pixel (a chart's border texel, a grazing face) has almost no
evidence: the photos say little about it, and what they say is mostly path-tracing and photo
noise divided by its tiny share of the pixel. The "ls" update (:mod:`solve.iterate`) adds a
weak membrane prior Σ (ρ_a − ρ_b)² over pairs of grid-neighbour texels that lie side by side
on the same surface, scaled so that it is negligible against the data of a well-seen texel
and decides only where the data is silent.

Two texels that are neighbours in the atlas are not always neighbours on the building: a
chart border separates the column from the roof. A pair is kept when the mean hit points of
the two texels (from every photo's sub-pixel rays) are less than ``max_gap`` texel sizes
apart and their mean normals agree within ``max_angle_deg``. The texel size in metres is the
median over the photos' neighbouring sub-rays of |Δposition| / |Δuv · (W, H)| (the atlas's
texel density; sim and most unwrappers keep it uniform).

Public objects
--------------
- :func:`surface_neighbours`
"""

from __future__ import annotations

import numpy as np

from solve.raycast import grid_neighbours
from solve.splat import texel_kernel


def _texel_size(hits_list, width: int, height: int) -> float:
    ratios = []
    for hits in hits_list:
        f = hits.front
        p = hits.position.astype(np.float64)
        uv = hits.uv.astype(np.float64) * (width, height)
        for a, b in grid_neighbours():
            ok = f[a] & f[b]
            dp = np.linalg.norm(p[b] - p[a], axis=-1)[ok]
            du = np.linalg.norm(uv[b] - uv[a], axis=-1)[ok]
            good = (du > 1e-6) & (dp > 0)
            ratios.append(dp[good] / du[good])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    return float(np.median(r)) if len(r) else float("nan")


def surface_neighbours(hits_list, width: int, height: int, *, max_gap: float = 2.5,
                       max_angle_deg: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a, b) of flat texel indices, 4-neighbours in the atlas and on the surface.

    Parameters
    ----------
    hits_list : the photos' :class:`solve.raycast.RayHits`
    width, height : texture size
    max_gap : the largest distance between the texels' mean hit points, in texel sizes
    max_angle_deg : the largest angle between their mean normals

    Returns
    -------
    a, b : (K,) int64 arrays (a < b), only texels some ray hits
    """
    n_tex = width * height
    psum = np.zeros((n_tex, 3))
    nsum = np.zeros((n_tex, 3))
    cnt = np.zeros(n_tex)
    for hits in hits_list:
        f = hits.front
        if not f.any():
            continue
        idx, _ = texel_kernel(hits.uv[f], width, height, "nearest")
        t = idx[:, 0]
        cnt += np.bincount(t, minlength=n_tex)
        for c in range(3):
            psum[:, c] += np.bincount(t, weights=hits.position[f][:, c], minlength=n_tex)
            nsum[:, c] += np.bincount(t, weights=hits.normal[f][:, c], minlength=n_tex)
    h = _texel_size(hits_list, width, height)
    if not np.isfinite(h) or not (cnt > 0).any():
        e = np.zeros(0, dtype=np.int64)
        return e, e
    with np.errstate(invalid="ignore", divide="ignore"):
        pos = psum / cnt[:, None]
        nrm = nsum / np.linalg.norm(nsum, axis=1, keepdims=True)
    grid = np.arange(n_tex).reshape(height, width)
    a = np.concatenate([grid[:, :-1].ravel(), grid[:-1, :].ravel()])
    b = np.concatenate([grid[:, 1:].ravel(), grid[1:, :].ravel()])
    ok = (cnt[a] > 0) & (cnt[b] > 0)
    a, b = a[ok], b[ok]
    gap = np.linalg.norm(pos[a] - pos[b], axis=1)
    cosang = np.sum(nrm[a] * nrm[b], axis=1)
    keep = (gap < max_gap * h) & (cosang > np.cos(np.radians(max_angle_deg)))
    return a[keep].astype(np.int64), b[keep].astype(np.int64)
