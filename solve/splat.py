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

**Compact storage** (issue 19). The footprint is the per-photo state kept across
iterations, so it is stored small: int32 pixel and texel indices (while they fit), float32
weights, and the weighted footprint and the unweighted coverage share one (pixel, texel)
index (:func:`build_footprints`): 16 bytes per entry for both, against 48 for two int64 /
float64 triplets — about 1.2 entries per pixel at S = 2 on the temple, so ≈ 20 bytes per
photo pixel. A photo is splatted tile by tile (:mod:`solve.raycast`) and the tiles' entries
concatenated; :class:`TexelGeometry` gathers, tile by tile too, what the smoothness prior
(:mod:`solve.smooth`) needs from the rays (each seen texel's mean hit point and normal, the
atlas's texel size), so that no photo's rays are kept.

Public objects
--------------
- :func:`texel_kernel` — (uv) → texel indices and weights
- :class:`Footprint`, :func:`build_footprint`, :func:`build_footprints`, :func:`concat_footprints`
- :class:`TexelGeometry` — streaming per-texel geometry and the surface-neighbour pairs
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

    @property
    def nbytes(self) -> int:
        """Bytes of the three arrays (shared arrays count in each footprint that holds them)."""
        return int(self.pixel.nbytes + self.texel.nbytes + self.weight.nbytes)


def _coalesce(key: np.ndarray, weights: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The sorted distinct keys and, per weight array, its sums over equal keys — what
    ``np.unique(key, return_inverse=True)`` + ``np.bincount`` give, with one stable argsort
    (radix/timsort: ≈ 3× faster on the rays' nearly sorted keys) and ``np.add.reduceat``
    (sums in the rays' own order, as bincount's)."""
    order = np.argsort(key, kind="stable")
    ks = key[order]
    start = np.empty(len(ks), dtype=bool)
    start[:1] = True
    np.not_equal(ks[1:], ks[:-1], out=start[1:])
    at = np.flatnonzero(start)
    return ks[at], [np.add.reduceat(np.asarray(w, dtype=np.float64)[order], at) if len(at) else
                    np.zeros(0) for w in weights]


def _index_dtype(n: int) -> type:
    return np.int32 if n < 2**31 else np.int64


def build_footprints(pixel: np.ndarray, uv: np.ndarray, ray_weight: np.ndarray,
                     ray_cover: np.ndarray, width: int, height: int, filter_type: str = "nearest",
                     rays_per_pixel: int = 1, n_pixels: int | None = None
                     ) -> tuple[Footprint, Footprint]:
    """The weighted footprint and the coverage of the same rays, sharing one compact index.

    Parameters
    ----------
    pixel, uv : as :func:`build_footprint`
    ray_weight : (N,) ≥ 0 — the footprint's ray weights (0 wherever ``ray_cover`` is 0)
    ray_cover : (N,) ≥ 0 — the coverage's ray weights (1 on a front-face hit)
    n_pixels : the photo's pixel count (picks the index dtype; None: from ``pixel``)

    Returns
    -------
    (footprint, coverage) : two :class:`Footprint` with the same ``pixel`` and ``texel``
        arrays (int32 while they fit) and float32 weights; the footprint has zero weights
        where a ray covers but does not count (it is the same as :func:`build_footprint` of
        ``ray_weight`` up to those zero entries)
    """
    keep = (np.asarray(ray_cover) > 0) | (np.asarray(ray_weight) > 0)
    pix = np.asarray(pixel, dtype=np.int64)[keep]
    w = np.asarray(ray_weight, dtype=np.float64)[keep] / rays_per_pixel
    cv = np.asarray(ray_cover, dtype=np.float64)[keep] / rays_per_pixel
    idx, kw = texel_kernel(np.asarray(uv)[keep], width, height, filter_type)
    n_tex = width * height
    npix = int(n_pixels) if n_pixels is not None else (int(pix.max()) + 1 if len(pix) else 1)
    pdt, tdt = _index_dtype(npix), _index_dtype(n_tex)
    if len(pix) == 0:
        e1, e2 = np.zeros(0, dtype=pdt), np.zeros(0, dtype=tdt)
        z = np.zeros(0, dtype=np.float32)
        return Footprint(e1, e2, z, n_tex), Footprint(e1, e2, z, n_tex)
    key = np.repeat(pix, idx.shape[1]) * n_tex + idx.ravel()
    uniq, (ws, cs) = _coalesce(key, [(kw * w[:, None]).ravel(), (kw * cv[:, None]).ravel()])
    nz = (ws > 0) | (cs > 0)
    uniq = uniq[nz]
    P = (uniq // n_tex).astype(pdt)
    T = (uniq % n_tex).astype(tdt)
    return (Footprint(P, T, ws[nz].astype(np.float32), n_tex),
            Footprint(P, T, cs[nz].astype(np.float32), n_tex))


def concat_footprints(parts: list[tuple[Footprint, Footprint]], n_texels: int
                      ) -> tuple[Footprint, Footprint]:
    """Join the (footprint, coverage) pairs of disjoint pixel sets (a photo's tiles)."""
    if len(parts) == 1:
        return parts[0]
    P = np.concatenate([f.pixel for f, _ in parts]) if parts else np.zeros(0, np.int32)
    T = np.concatenate([f.texel for f, _ in parts]) if parts else np.zeros(0, np.int32)
    W = np.concatenate([f.weight for f, _ in parts]) if parts else np.zeros(0, np.float32)
    C = np.concatenate([c.weight for _, c in parts]) if parts else np.zeros(0, np.float32)
    return Footprint(P, T, W, n_texels), Footprint(P, T, C, n_texels)


#: texel-size samples kept per :meth:`TexelGeometry.add` (a strided subsample beyond it)
MAX_RATIO_SAMPLES = 1 << 18


class TexelGeometry:
    """What the surface-neighbour prior needs from the rays, gathered tile by tile.

    Per seen texel (sparse: sorted texel ids) the sums of hit positions and normals and the
    ray count; and samples of |Δposition| / |Δuv·(W, H)| over neighbouring front-face rays
    (their median is the atlas's texel size in metres). :meth:`neighbours` then gives the
    same pairs as :func:`solve.smooth.surface_neighbours` of all the rays at once (exactly,
    while no tile has more than :data:`MAX_RATIO_SAMPLES` ray pairs; beyond that the median
    comes from a strided subsample of the pairs, taken before their differences are computed).
    """

    def __init__(self, width: int, height: int):
        self.width, self.height = int(width), int(height)
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 7))  # position (3), normal (3), count
        self.ratios: list[np.ndarray] = []

    def _merge(self, keys: np.ndarray, sums: np.ndarray) -> None:
        if len(self.keys) == 0:
            self.keys, self.sums = keys, sums
            return
        k = np.concatenate([self.keys, keys])
        uniq, inv = np.unique(k, return_inverse=True)
        v = np.concatenate([self.sums, sums])
        self.keys = uniq
        self.sums = np.stack([np.bincount(inv, weights=v[:, c], minlength=len(uniq))
                              for c in range(7)], axis=1)

    def add(self, hits) -> None:
        """Add the rays of a :class:`solve.raycast.RayHits` (a tile or a whole photo)."""
        from solve.raycast import grid_neighbours

        f = hits.front
        if not f.any():
            return
        idx, _ = texel_kernel(hits.uv[f], self.width, self.height, "nearest")
        pf, nf = hits.position[f], hits.normal[f]  # gathered once, not once per column
        uniq, cols = _coalesce(idx[:, 0], [pf[:, 0], pf[:, 1], pf[:, 2], nf[:, 0], nf[:, 1], nf[:, 2],
                                           np.ones(len(idx))])
        del pf, nf
        self._merge(uniq, np.stack(cols, axis=1))
        scale = np.array([self.width, self.height], dtype=np.float64)
        pairs = [(a, b, f[a] & f[b]) for a, b in grid_neighbours()]
        n_ok = sum(int(ok.sum()) for _, _, ok in pairs)
        step = max(1, -(-n_ok // MAX_RATIO_SAMPLES))  # subsample the pairs before the arithmetic
        parts = []
        for a, b, ok in pairs:  # the front-face pairs only
            r, c = np.unravel_index(np.flatnonzero(ok)[::step], ok.shape)
            ra, ca = r + (a[0].start or 0), c + (a[1].start or 0)
            rb, cb = r + (b[0].start or 0), c + (b[1].start or 0)
            d = hits.position[rb, cb].astype(np.float64) - hits.position[ra, ca]
            dp = np.sqrt(np.einsum("ij,ij->i", d, d))
            d = (hits.uv[rb, cb].astype(np.float64) - hits.uv[ra, ca]) * scale
            du = np.sqrt(np.einsum("ij,ij->i", d, d))
            good = (du > 1e-6) & (dp > 0)
            parts.append(dp[good] / du[good])
        self.ratios.append(np.concatenate(parts).astype(np.float32))

    def merge(self, other: "TexelGeometry") -> None:
        """Add another photo's geometry (same texture size)."""
        self._merge(other.keys, other.sums)
        self.ratios += other.ratios

    @property
    def nbytes(self) -> int:
        return int(self.keys.nbytes + self.sums.nbytes + sum(r.nbytes for r in self.ratios))

    def texel_size(self) -> float:
        r = np.concatenate(self.ratios) if self.ratios else np.zeros(0)
        return float(np.median(r)) if len(r) else float("nan")

    def neighbours(self, *, max_gap: float = 2.5, max_angle_deg: float = 25.0
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (a, b) of flat texel ids, 4-neighbours in the atlas and on the surface
        (the rule of :func:`solve.smooth.surface_neighbours`): horizontal pairs first, then
        vertical ones, each in row-major order."""
        e = np.zeros(0, dtype=np.int64)
        h = self.texel_size()
        keys = self.keys
        if not np.isfinite(h) or len(keys) == 0:
            return e, e
        cnt = self.sums[:, 6]
        with np.errstate(invalid="ignore", divide="ignore"):
            pos = self.sums[:, :3] / cnt[:, None]
            nsum = self.sums[:, 3:6]
            nrm = nsum / np.linalg.norm(nsum, axis=1, keepdims=True)
        out_a, out_b = [], []
        W = self.width
        for step, valid in ((1, (keys % W) < W - 1), (W, keys + W < W * self.height)):
            ia = np.flatnonzero(valid)
            j = np.searchsorted(keys, keys[ia] + step)
            j = np.minimum(j, len(keys) - 1)
            found = keys[j] == keys[ia] + step
            ia, ib = ia[found], j[found]
            gap = np.linalg.norm(pos[ia] - pos[ib], axis=1)
            cosang = np.sum(nrm[ia] * nrm[ib], axis=1)
            keep = (gap < max_gap * h) & (cosang > np.cos(np.radians(max_angle_deg)))
            out_a.append(keys[ia[keep]])
            out_b.append(keys[ib[keep]])
        return np.concatenate(out_a).astype(np.int64), np.concatenate(out_b).astype(np.int64)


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
