"""Demosaicing of a float HDR Bayer mosaic (done once, after the merge).

Three methods, by name (``calibrate hdr --demosaic NAME``, :data:`METHODS`):

- ``hue`` (the default, the fastest): Malvar, He & Cutler 2004 green ("high-quality linear
  interpolation": bilinear corrected by the photosite colour's Laplacian, their 5×5
  gain-optimised filters), then R and B by colour-ratio (smooth hue, Cok 1987) interpolation.
  Linear green, so it commutes with the HDR scale and works on float data of any range,
  unlike LibRaw's AHD/VNG/DCB (16-bit integers) and OpenCV's ``demosaicing`` (8/16-bit).
- ``menon-log`` (:func:`demosaic_Menon2007_log`, about half the error on texture near the
  Nyquist rate, about twice the CPU): Menon, Andriani & Calvagno 2007 (DDFAPD) in the log
  domain, with a soft green decision and two refining passes (docs/hdr.md "Demosaicing").
- ``mlri-log`` (:func:`demosaic_MLRI_log`, the most accurate on the virtual sensor, about 1.6×
  menon-log's CPU): menon-log's green, then R and B by minimized-Laplacian residual
  interpolation (Kiku et al. 2014) and one adaptive-residual pass that re-estimates the green
  from them (Monno et al. 2015), in the same log domain with the same HDR clamps (looser:
  :data:`RI_HDR_CONTRAST`, :data:`RI_RANGE_SLACK`).

HDR safeguard: a filter with negative lobes rings at edges of 10⁴–10⁵ contrast (the sun disk,
its reflection in a mirror ball) and can go negative. In ``hue`` each interpolated value is
clamped to the range of its same-colour 3×3 neighbours; in ``menon-log`` (and ``mlri-log``) to
the range of the 5×5 photosites around it, and to its same-colour 3×3 neighbours' where their contrast exceeds
:data:`HDR_CONTRAST`. Measured samples are kept unchanged.

All three work in row chunks with a few rows of context (:func:`hue_planes`, :func:`menon_planes`,
:func:`demosaic_planes`: what ``calibrate.hdr`` runs in parallel threads), so memory stays at
the output plus a few chunk-sized temporaries. Borders are reflected about the edge photosite
(``BORDER_REFLECT_101``), which preserves the CFA phase.

Public objects
--------------
- :func:`demosaic` — by name; :data:`METHODS`, :data:`DEFAULT_METHOD`, :data:`CHUNKED`,
  :data:`DESCRIPTIONS` (the EXR header's ``demosaic`` attribute)
- :func:`demosaic_planes` — rows r0:r1 as (3, n, W) planes with a chunked method (the HDR
  pipeline's entry); :func:`log_offset` — the one offset every ``menon-log`` chunk needs
- :func:`demosaic_Menon2007_log`, :func:`menon_planes` — ``menon-log``
- :func:`demosaic_MLRI_log` (``menon_planes(..., residual=True)``) — ``mlri-log``;
  :data:`LOG_METHODS` — the methods that take :func:`log_offset`
- :func:`demosaic_hue_Cok1987`, :func:`hue_planes` — ``hue``
- :func:`demosaic_Malvar2004` — the linear 5×5 method (green stage of ``hue``)
- :func:`demosaic_bilinear` — the plain bilinear reference

References
----------
- H. S. Malvar, L.-W. He, R. Cutler, "High-quality linear interpolation for demosaicing of
  Bayer-patterned color images", ICASSP 2004, doi:10.1109/ICASSP.2004.1326587.
- D. Menon, S. Andriani, G. Calvagno, "Demosaicing with directional filtering and a posteriori
  decision", IEEE Trans. Image Processing 16(1), 2007, doi:10.1109/TIP.2006.884928.
- D. Kiku, Y. Monno, M. Tanaka, M. Okutomi, "Minimized-Laplacian residual interpolation for
  color image demosaicking", Proc. SPIE 9023, 2014, doi:10.1117/12.2038425.
- Y. Monno, D. Kiku, M. Tanaka, M. Okutomi, "Adaptive residual interpolation for color image
  demosaicking", ICIP 2015, doi:10.1109/ICIP.2015.7351401.
"""

from __future__ import annotations

import numpy as np

from rigs.errors import CalibrateError


class DemosaicError(CalibrateError):
    """The mosaic or CFA description cannot be demosaiced."""


_F = {
    # G at R or B sites
    "g_at_rb": np.array([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1],
                         [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]], np.float32) / 8,
    # R (B) at a G site whose row holds R (B): horizontal neighbours
    "rb_at_g_row": np.array([[0, 0, 0.5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1],
                             [0, -1, 0, -1, 0], [0, 0, 0.5, 0, 0]], np.float32) / 8,
    # R (B) at B (R) sites: diagonal neighbours
    "rb_at_br": np.array([[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5],
                          [0, 2, 0, 2, 0], [0, 0, -1.5, 0, 0]], np.float32) / 8,
}
_F["rb_at_g_col"] = np.ascontiguousarray(_F["rb_at_g_row"].T)
_BILINEAR = {
    "g": np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], np.float32) / 4,
    "rb": np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4,
}


def _check(mosaic: np.ndarray, cfa) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(mosaic)
    if m.ndim != 2 or m.shape[0] < 4 or m.shape[1] < 4 or m.shape[0] % 2 or m.shape[1] % 2:
        raise DemosaicError(f"expected an (H, W) mosaic with even H, W ≥ 4, got {m.shape}")
    c = np.asarray(cfa, np.uint8).reshape(2, 2)
    if sorted(c.reshape(-1).tolist()) != [0, 1, 1, 2]:
        raise DemosaicError(f"CFA {c.tolist()} is not a Bayer pattern (two G, one R, one B)")
    if c[0, 0] == 1 and c[1, 1] != 1 or c[0, 1] == 1 and c[1, 0] != 1:
        raise DemosaicError(f"CFA {c.tolist()} is not a Bayer pattern (G on a diagonal)")
    return m.astype(np.float32, copy=False), c


def _neighbour_offsets(cfa: np.ndarray, dy: int, dx: int, color: int) -> list[tuple[int, int]]:
    """Offsets in the 3×3 neighbourhood of site (dy, dx) holding ``color``."""
    return [(oy, ox) for oy in (-1, 0, 1) for ox in (-1, 0, 1)
            if (oy or ox) and cfa[(dy + oy) % 2, (dx + ox) % 2] == color]


def demosaic_Malvar2004(mosaic: np.ndarray, cfa, *, rows: int = 512, clamp: bool = True,
                        out: np.ndarray | None = None, channels: tuple[int, ...] = (0, 1, 2)) -> np.ndarray:
    """Malvar–He–Cutler demosaicing of a float Bayer mosaic.

    Parameters
    ----------
    mosaic : (H, W) float32 — one value per photosite (any range; HDR)
    cfa : (2, 2) — colour of the top-left tile, 0 = R, 1 = G, 2 = B
    rows : int — rows per chunk
    clamp : bool — clamp interpolated values to the same-colour 3×3 neighbour range
    out : (H, W, 3) float32, optional — output buffer
    channels : which output channels to fill (e.g. ``(1,)``: the green plane only)

    Returns
    -------
    (H, W, 3) float32, channels R, G, B (camera colour)
    """
    import cv2

    m, c = _check(mosaic, cfa)
    h, w = m.shape
    if out is None:
        out = np.empty((h, w, 3), np.float32)
    rows = max(2, rows - rows % 2)
    halo = 2
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        a0, a1 = max(0, r0 - halo), min(h, r1 + halo)
        chunk = m[a0:a1]
        # pad to a full 2-row halo with reflection (keeps the CFA phase: halo is even)
        top, bot = halo - (r0 - a0), halo - (a1 - r1)
        p = cv2.copyMakeBorder(np.ascontiguousarray(chunk), top, bot, 2, 2, cv2.BORDER_REFLECT_101)
        keys = _F if channels != (1,) else {"g_at_rb": _F["g_at_rb"]}
        filt = {k: cv2.filter2D(p, cv2.CV_32F, k_, borderType=cv2.BORDER_REFLECT_101)
                for k, k_ in keys.items()}
        n = r1 - r0
        for dy in (0, 1):
            for dx in (0, 1):
                site = int(c[dy, dx])
                ys = slice(halo + dy, halo + n, 2)
                xs = slice(2 + dx, 2 + w, 2)
                oy, ox = slice(dy, n, 2), slice(dx, w, 2)
                for col in channels:
                    if col == site:
                        out[r0:r1][oy, ox, col] = p[ys, xs]
                        continue
                    if col == 1:
                        key = "g_at_rb"
                    elif site == 1:
                        # is `col` the horizontal neighbour of this G site?
                        key = "rb_at_g_row" if c[dy, (dx + 1) % 2] == col else "rb_at_g_col"
                    else:
                        key = "rb_at_br"
                    v = filt[key][ys, xs]
                    if clamp:
                        nb = [p[halo + dy + a:halo + n + a:2, 2 + dx + b:2 + w + b:2]
                              for a, b in _neighbour_offsets(c, dy, dx, col)]
                        lo = nb[0].copy()
                        hi = nb[0].copy()
                        for q in nb[1:]:
                            np.minimum(lo, q, out=lo)
                            np.maximum(hi, q, out=hi)
                        v = np.clip(v, lo, hi)
                    out[r0:r1][oy, ox, col] = v
    return out


def demosaic_bilinear(mosaic: np.ndarray, cfa) -> np.ndarray:
    """Bilinear demosaicing (reference; blurrier than Malvar 2004)."""
    import cv2

    m, c = _check(mosaic, cfa)
    h, w = m.shape
    out = np.empty((h, w, 3), np.float32)
    for col in (0, 1, 2):
        plane = np.where(_mask(c, col, h, w), m, np.float32(0)).astype(np.float32)
        k = _BILINEAR["g" if col == 1 else "rb"]
        out[..., col] = cv2.filter2D(plane, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT_101)
    return out


def _mask(c: np.ndarray, col: int, h: int, w: int) -> np.ndarray:
    return np.tile(c == col, (h // 2, w // 2))


def demosaic_hue_Cok1987(mosaic: np.ndarray, cfa, *, rows: int = 512, clamp: bool = True,
                         out: np.ndarray | None = None) -> np.ndarray:
    """Green by Malvar–He–Cutler 2004, then R and B by smooth hue transition (Cok 1987).

    The green plane is :func:`demosaic_Malvar2004`'s (clamped). R and B at the other sites
    are ``G × K`` with ``K = X / G`` the colour *ratio* of the same-colour neighbours,
    interpolated bilinearly (Cok 1987): natural scenes are close to locally constant hue
    (colour ∝ luminance), so ratios are smooth where differences are not — differences
    carry the luminance texture, which is what makes linear and colour-difference methods
    alias on fine texture. Ratio interpolation is scale-invariant (it works unchanged on
    HDR data) and bounded: K is a convex combination of its neighbours' ratios, so no
    overshoot at HDR edges. Neighbours where G ≤ 0 or X ≤ 0 (noise in the dark) carry no
    ratio; where no neighbour does, the bilinear value is used. On the sensor model's
    brackets it halves the p95 error of plain Malvar 2004 (docs/hdr.md).

    The work is :func:`hue_planes` per row chunk (planar, what the HDR pipeline calls
    directly).

    References
    ----------
    - D. R. Cok, "Signal processing method and apparatus for producing interpolated
      chrominance values in a sampled color image signal", US Patent 4,642,678 (1987).
    - H. S. Malvar, L.-W. He, R. Cutler, ICASSP 2004, doi:10.1109/ICASSP.2004.1326587.
    """
    m, c = _check(mosaic, cfa)
    h, w = m.shape
    if out is None:
        out = np.empty((h, w, 3), np.float32)
    rows = max(2, rows - rows % 2)
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        planes = hue_planes(m, c, r0, r1, clamp=clamp)
        for col in range(3):
            out[r0:r1, :, col] = planes[col]
    return out


#: rows of context each side of a chunk :func:`hue_planes` reads (Malvar's 5×5 needs 2; the
#: ratio interpolation of Malvar's green 1 more; 4 keeps the CFA phase and a margin)
HUE_PAD = 4


def hue_planes(mosaic: np.ndarray, cfa, r0: int, r1: int, *, clamp: bool = True) -> np.ndarray:
    """Rows ``r0:r1`` of :func:`demosaic_hue_Cok1987` as (3, r1 − r0, W) float32 planes R, G, B.

    Reads rows ``r0 − 4 … r1 + 4`` of ``mosaic`` (clipped to the image; borders reflected as
    in the whole-image call), so chunks computed independently — e.g. in parallel threads —
    tile the image exactly. ``cfa`` is the tile at row 0. The R and B interpolation works on
    quarter-resolution site planes (see the comment inside) instead of full-size sparse
    planes, masks and filters, which is what made this stage slow; the result equals the
    full-size formulation to float rounding (tests/test_hdr_speed.py).
    """

    m = mosaic
    h, w = m.shape
    a0, a1 = max(0, r0 - HUE_PAD), min(h, r1 + HUE_PAD)
    sub = np.ascontiguousarray(m[a0:a1], dtype=np.float32)
    cc = np.roll(np.asarray(cfa, np.uint8).reshape(2, 2), -(a0 % 2), axis=0)
    sh, sw = sub.shape
    g = _malvar_green(sub, cc, clamp)
    res = np.empty((3, r1 - r0, w), np.float32)
    res[1] = g[r0 - a0: r1 - a0]
    for col in (0, 2):
        (dy, dx), = [(y, x) for y in (0, 1) for x in (0, 1) if cc[y, x] == col]
        s_s, g_s = sub[dy::2, dx::2], g[dy::2, dx::2]
        v_s = (g_s > 0) & (s_s > 0)
        ratio = np.zeros(s_s.shape, np.float32)
        np.divide(s_s, g_s, out=ratio, where=v_s)
        est = np.empty((sh, sw), np.float32)
        est[dy::2, dx::2] = s_s
        # the bilinear kernel [1 2 1; 2 4 2; 1 2 1]/4 on a plane that is zero off the sites is,
        # at each other phase, the mean of the 2 (same row / same column) or 4 (diagonal)
        # nearest sites — and BORDER_REFLECT_101 at full resolution is edge replication of
        # the quarter-resolution site planes: so it is computed there (as the clamp range:
        # the same neighbours' min and max), a quarter of the work of full-size filters
        planes = [np.pad(q, 1, mode="edge") for q in (ratio, v_s.astype(np.float32), s_s)]
        h2, w2 = s_s.shape
        for oy, ox in ((0, 1), (1, 0), (1, 1)):
            ys = [1] if oy == 0 else [1 - dy, 2 - dy]
            xs = [1] if ox == 0 else [1 - dx, 2 - dx]
            nbr = [[pl[y0:y0 + h2, x0:x0 + w2] for y0 in ys for x0 in xs] for pl in planes]
            wgt = np.float32(0.5 if len(nbr[0]) == 2 else 0.25)
            num, den, bil = ((sum(q[1:], q[0]) * wgt) for q in nbr)
            py, px = (dy + oy) % 2, (dx + ox) % 2
            gp = g[py::2, px::2]
            dm = den > 1e-6
            e = np.where(dm, gp * num / np.where(dm, den, 1), bil)
            if clamp:
                # within the same-colour 3×3 neighbours' range: G and K each are, their
                # product need not be at an HDR edge (G from one side, K from the other)
                q = nbr[2]
                lo, hi = q[0], q[0]
                for r in q[1:]:
                    lo, hi = np.minimum(lo, r), np.maximum(hi, r)
                np.maximum(e, lo, out=e)
                np.minimum(e, hi, out=e)
            est[py::2, px::2] = e
        res[col] = est[r0 - a0: r1 - a0]
    return res


def _malvar_green(sub: np.ndarray, c: np.ndarray, clamp: bool) -> np.ndarray:
    """The green plane of :func:`demosaic_Malvar2004` on one chunk (its single-chunk case)."""
    import cv2

    h, w = sub.shape
    halo = 2
    p = cv2.copyMakeBorder(sub, halo, halo, 2, 2, cv2.BORDER_REFLECT_101)
    filt = cv2.filter2D(p, cv2.CV_32F, _F["g_at_rb"], borderType=cv2.BORDER_REFLECT_101)
    g = np.empty((h, w), np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            ys, xs = slice(halo + dy, halo + h, 2), slice(2 + dx, 2 + w, 2)
            if c[dy, dx] == 1:
                g[dy::2, dx::2] = p[ys, xs]
                continue
            v = filt[ys, xs]
            if clamp:
                nb = [p[halo + dy + a:halo + h + a:2, 2 + dx + b:2 + w + b:2]
                      for a, b in _neighbour_offsets(c, dy, dx, 1)]
                lo = np.minimum(np.minimum(nb[0], nb[1]), np.minimum(nb[2], nb[3]))
                hi = np.maximum(np.maximum(nb[0], nb[1]), np.maximum(nb[2], nb[3]))
                v = np.minimum(np.maximum(v, lo), hi)
            g[dy::2, dx::2] = v
    return g


# --------------------------------------------------------------------------------------------
# Menon 2007 (DDFAPD) in the log domain — the default since issue 15 (docs/hdr.md)

#: the log offset, as a fraction of the mosaic's median positive value (:func:`log_offset`)
LOG_OFFSET = 1e-3
#: rows (and columns) of context each side of a chunk :func:`menon_planes` reads: the
#: directional green (2) + its classifier (2 + 2) + R/B (2) + 3 per refining pass, rounded up
MENON_PAD = 16  # (+1 to start on an R photosite)
#: the local contrast (max / min of the same-colour photosites in the 5×5 block) above which a
#: value is clamped to its 3×3 same-colour neighbours' range (HDR edges: the sun, its mirror)
HDR_CONTRAST = 4.0
#: the soft green decision's ε (log units, so dimensionless): ``w = 1 / (d + ε)²``
SOFT_EPS = 1e-2
#: passes of Menon's refining step (2: each pass re-imposes locally constant colour ratios;
#: the second gains ≈ 6 % in error on the demo's photos and is neutral on real HDR images)
REFINE_PASSES = 2

_H5 = np.array([[-0.25, 0.5, 0.5, 0.5, -0.25]], np.float32)  # Menon's h0 + h1 (Hamilton–Adams)
_DK = np.array([[0, 0, 1, 0, 1], [0, 0, 0, 1, 0], [0, 0, 3, 0, 3], [0, 0, 0, 1, 0], [0, 0, 1, 0, 1]],
               np.float32)  # the classifier's window (Menon 2007 eq. 6, as colour-demosaicing)
_KB = np.array([[0.5, 0, 0.5]], np.float32)
_F3 = np.full((1, 3), 1 / 3, np.float32)


def log_offset(mosaic: np.ndarray) -> float:
    """The offset ``c`` of :func:`menon_planes`' log domain, ``log(x + c)``: :data:`LOG_OFFSET` ×
    the median of the mosaic's positive photosites (a strided sample). It scales with the image,
    so the method stays exactly scale-equivariant, and it keeps photosites at or below the
    noise floor (≤ 0 after the black level) from dominating the log. Compute it once per image
    and pass it to every chunk (chunks then tile the image exactly)."""
    m = np.asarray(mosaic)
    step = max(1, int(np.sqrt(m.size / 262144)))
    s = m[::step, ::step]
    s = s[np.isfinite(s) & (s > 0)]
    return float(LOG_OFFSET * np.median(s)) if s.size else 1.0


def _shifter(X: np.ndarray):
    """``sh(di, dj)[i, j] = X[i + di, j + dj]`` (|di|, |dj| ≤ 1; edges replicated): views."""
    import cv2

    h2, w2 = X.shape
    Xp = cv2.copyMakeBorder(X, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    return lambda di, dj: Xp[1 + di:1 + di + h2, 1 + dj:1 + dj + w2]


def _blend(GH: np.ndarray, GV: np.ndarray, dH: np.ndarray, dV: np.ndarray, e: np.float32) -> np.ndarray:
    """``(wH GH + wV GV) / (wH + wV)`` with ``w = 1 / (d + e)²``."""
    a, b = dV + e, dH + e
    a *= a
    b *= b
    wh = a / (a + b)
    return GV + wh * (GH - GV)


def _sel(mf: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.where(mf, a, b)`` for a 0/1 float mask and finite values: ``b + mf (a − b)`` (exact
    for 0/1; several times faster than ``np.where`` here)."""
    d = a - b
    d *= mf
    d += b
    return d


def _menon_rggb(R, Gr, Gb, B, *, green_only: bool = False):
    """Menon, Andriani & Calvagno 2007 on the four quarter-resolution site planes of an RGGB
    mosaic (R at (2i, 2j), Gr at (2i, 2j+1), Gb at (2i+1, 2j), B at (2i+1, 2j+1)).

    The arithmetic of ``colour_demosaicing.demosaicing_CFA_Bayer_Menon2007`` (directional
    green with Hamilton–Adams filters, the classifier of colour-difference gradients over
    Menon's 5×5 window, R/B by colour differences along the chosen direction, the refining
    step), written on site planes: every full-resolution neighbour is a shifted site plane,
    so each step costs one pass over the photosites that need it instead of a masked pass
    over the whole image (tests/test_demosaic.py checks it against the full-resolution
    formulation). Returns the 8 interpolated planes: G at R, B; R at Gr, Gb, B; B at Gr, Gb, R
    (``green_only``: G at R and B alone, the last pass's R and B update skipped — "mlri-log").
    """
    r, gr, gb, b = (_shifter(x) for x in (R, Gr, Gb, B))
    q, h = np.float32(0.25), np.float32(0.5)
    # directional green at R (2i, 2j) and B (2i+1, 2j+1): 0.5(G left + right) + 0.5 X − 0.25(X ± 2)
    GHR = h * (gr(0, -1) + Gr + R) - q * (r(0, -1) + r(0, 1))
    GVR = h * (gb(-1, 0) + Gb + R) - q * (r(-1, 0) + r(1, 0))
    GHB = h * (Gb + gb(0, 1) + B) - q * (b(0, -1) + b(0, 1))
    GVB = h * (Gr + gr(1, 0) + B) - q * (b(-1, 0) + b(1, 0))
    # colour differences, their gradients two photosites apart, the classifier's sums
    ch_r, cv_r, ch_b, cv_b = (_shifter(x) for x in (R - GHR, R - GVR, B - GHB, B - GVB))
    DHR, DVR = np.abs(ch_r(0, 0) - ch_r(0, 1)), np.abs(cv_r(0, 0) - cv_r(1, 0))
    DHB, DVB = np.abs(ch_b(0, 0) - ch_b(0, 1)), np.abs(cv_b(0, 0) - cv_b(1, 0))
    dhr, dvr, dhb, dvb = (_shifter(x) for x in (DHR, DVR, DHB, DVB))
    three = np.float32(3)
    # d_H(y, x) = 3[D(y, x) + D(y, x−2)] + D(y±2, x) + D(y±2, x−2) + D(y±1, x−1), d_V its transpose
    dVR = three * (DVR + dvr(-1, 0)) + dvr(0, -1) + dvr(0, 1) + dvr(-1, -1) + dvr(-1, 1) + dvb(-1, -1) + dvb(-1, 0)
    dHR = three * (DHR + dhr(0, -1)) + dhr(-1, 0) + dhr(1, 0) + dhr(-1, -1) + dhr(1, -1) + dhb(-1, -1) + dhb(0, -1)
    dVB = three * (DVB + dvb(-1, 0)) + dvb(0, -1) + dvb(0, 1) + dvb(-1, -1) + dvb(-1, 1) + dvr(0, 0) + dvr(0, 1)
    dHB = three * (DHB + dhb(0, -1)) + dhb(-1, 0) + dhb(1, 0) + dhb(-1, -1) + dhb(1, -1) + dhr(0, 0) + dhr(1, 0)
    del ch_r, cv_r, ch_b, cv_b, dhr, dvr, dhb, dvb, DHR, DVR, DHB, DVB
    # 1: horizontal (Menon's hard decision, for R and B), as float masks (_sel)
    MR, MB = (dVR >= dHR).astype(np.float32), (dVB >= dHB).astype(np.float32)
    # green: the two directional estimates weighted by the inverse square of their classifier
    # sums (a soft decision, as GBTF: Pekkucuksen & Altunbasak 2010) — the hard decision's
    # 1D estimate is noisier than a 2D one where neither direction dominates
    e = np.float32(SOFT_EPS)
    GR = _blend(GHR, GVR, dHR, dVR, e)
    GB = _blend(GHB, GVB, dHB, dVB, e)
    del GHR, GVR, GHB, GVB
    # R, B at the green sites: G + the mean colour difference of the two same-colour neighbours
    cr, cb = _shifter(R - GR), _shifter(B - GB)
    R_gr = Gr + h * (cr(0, 0) + cr(0, 1))
    R_gb = Gb + h * (cr(0, 0) + cr(1, 0))
    B_gb = Gb + h * (cb(0, -1) + cb(0, 0))
    B_gr = Gr + h * (cb(-1, 0) + cb(0, 0))
    # R at B, B at R: along the classifier's direction, through the green sites' R − B
    dgr, dgb = _shifter(R_gr - B_gr), _shifter(R_gb - B_gb)
    R_b = B + h * _sel(MB, dgb(0, 0) + dgb(0, 1), dgr(0, 0) + dgr(1, 0))
    B_r = R - h * _sel(MR, dgr(0, -1) + dgr(0, 0), dgb(-1, 0) + dgb(0, 0))
    del cr, cb, dgr, dgb
    third = np.float32(1 / 3)
    for i in range(REFINE_PASSES):
        # the refining step: green at R and B from the mean of R − G (B − G) along the direction
        rgr, rgb_, bgr, bgb = (_shifter(x) for x in (R_gr - Gr, R_gb - Gb, B_gr - Gr, B_gb - Gb))
        GR = R - third * ((R - GR) + _sel(MR, rgr(0, -1) + rgr(0, 0), rgb_(-1, 0) + rgb_(0, 0)))
        GB = B - third * ((B - GB) + _sel(MB, bgb(0, 0) + bgb(0, 1), bgr(0, 0) + bgr(1, 0)))
        del rgr, rgb_, bgr, bgb
        if green_only and i == REFINE_PASSES - 1:
            return GR, GB
        cr, cb = _shifter(R - GR), _shifter(B - GB)
        R_gb = Gb + h * (cr(0, 0) + cr(1, 0))
        R_gr = Gr + h * (cr(0, 0) + cr(0, 1))
        B_gr = Gr + h * (cb(-1, 0) + cb(0, 0))
        B_gb = Gb + h * (cb(0, -1) + cb(0, 0))
        # R − B at the green sites (refined) and at B (R) sites (before this update)
        dgr, dgb = _shifter(R_gr - B_gr), _shifter(R_gb - B_gb)
        R_b = B + third * ((R_b - B) + _sel(MB, dgb(0, 0) + dgb(0, 1), dgr(0, 0) + dgr(1, 0)))
        B_r = R - third * ((R - B_r) + _sel(MR, dgr(0, -1) + dgr(0, 0), dgb(-1, 0) + dgb(0, 0)))
        del cr, cb, dgr, dgb
    if green_only:  # REFINE_PASSES = 0
        return GR, GB
    return GR, GB, R_gr, R_gb, R_b, B_gr, B_gb, B_r



# --------------------------------------------------------------------------------------------
# Residual interpolation in the log domain ("mlri-log", issue 15): Menon's green, then R and B
# by minimized-Laplacian residual interpolation, the green re-estimated from them once (ARI)

#: the regression window's radius on the site planes (1: 3×3 same-colour photosites, a 5×5
#: photosite window; measured on the demo's photos, 2 — Kiku et al.'s 9×9 — is no better)
RI_RADIUS = 1
#: the regression's ε (log units², so dimensionless): ``a = Σ ΔI Δp / (Σ ΔI² + ε)``
RI_EPS = 1e-4
#: alternating passes (ARI: green from the interpolated R and B, then R and B from that green)
RI_PASSES = 1
#: "mlri-log"'s HDR clamp threshold: the same-colour 3×3 clamp acts above this local contrast
#: (4, menon-log's, clips real texture across the demo's shadow edges: p95 12.4 vs 11.9 %)
RI_HDR_CONTRAST = 16.0
#: "mlri-log"'s range clamp: within [min / s, max × s] of the 5×5 photosites where their contrast
#: is below :data:`RI_HDR_CONTRAST` (s = 1, menon-log's, costs 0.05 points of median on the demo)
RI_RANGE_SLACK = 1.5
#: rows of context each side of a chunk that "mlri-log" reads: Menon's, plus per residual step
#: the Laplacian, the two window sums and the neighbour average (2 + 2·RI_RADIUS site rows)
RI_PAD = MENON_PAD + 2 * (2 + 2 * RI_RADIUS) * (1 + 2 * RI_PASSES)


def _slope(g: np.ndarray, p: np.ndarray, r: int, eps: np.float32) -> np.ndarray:
    """The window-averaged MLRI slope ``ā`` of ``p ≈ a g + b`` on one site plane (Kiku et al. 2014:
    the slope that minimises the Laplacian energy of the residual, ``a = Σ Δg Δp / (Σ Δg² + ε)``
    over each (2r+1)² window, then averaged over the windows covering each site, as the guided
    filter does). The intercept is not needed: the output at a site between samples is
    ``ā g + mean(p − ā g)`` of its sample neighbours (see :func:`_mlri_rggb`)."""
    import cv2

    k = (2 * r + 1, 2 * r + 1)
    lap = np.array([[0, -1, 0], [-1, 4, -1], [0, -1, 0]], np.float32)
    dg = cv2.filter2D(g, cv2.CV_32F, lap, borderType=cv2.BORDER_REPLICATE)
    dp = cv2.filter2D(p, cv2.CV_32F, lap, borderType=cv2.BORDER_REPLICATE)
    num = cv2.boxFilter(dg * dp, cv2.CV_32F, k, borderType=cv2.BORDER_REPLICATE)
    den = cv2.boxFilter(dg * dg, cv2.CV_32F, k, borderType=cv2.BORDER_REPLICATE)
    den += eps
    a = num / den
    return cv2.boxFilter(a, cv2.CV_32F, k, borderType=cv2.BORDER_REPLICATE)


def _mlri_rggb(R, Gr, Gb, B, GR, GB, *, passes: int = RI_PASSES, r: int = RI_RADIUS, eps: float = RI_EPS,
               green_clamp=None):
    """R and B by minimized-Laplacian residual interpolation (MLRI, Kiku et al. 2014) guided by
    the green planes (G at R: ``GR``, at B: ``GB``, measured at Gr, Gb), then ``passes`` times
    (adaptive residual interpolation, Monno et al. 2015) the green at R and B re-interpolated
    guided by R (B) and R, B again — on the four site planes of an RGGB chunk, log domain.

    At a sample site ``X = ā I + (X − ā I)``; between samples the slope ``ā`` and the residual
    ``X − ā I`` are averaged from the 2 or 4 nearest samples (bilinear residual interpolation)
    and the guide is the site's own value. With ``ā = 1`` this is Menon's colour-difference step
    (constant hue in the log domain); the regressed slope follows a channel whose contrast is
    not the guide's (a coloured texture, a saturated patch). ``green_clamp(GR, GB)``, when given,
    clamps the green planes in place each time before they guide R and B (the HDR clamps).
    Returns the 8 planes of :func:`_menon_rggb`: G at R, B; R at Gr, Gb, B; B at Gr, Gb, R."""
    h, q = np.float32(0.5), np.float32(0.25)
    e = np.float32(eps)

    def two(s, a, b, g):  # ½ (ā_a + ā_b) g + ½ (q_a + q_b): a site between two samples
        sa, sq = s
        v = sa(*a) + sa(*b)
        v *= g
        v += sq(*a)
        v += sq(*b)
        v *= h
        return v

    def four(s, a, g):  # the same between four samples (offsets a, each ∈ {(di, dj)})
        sa, sq = s
        v = sa(*a[0]) + sa(*a[1]) + sa(*a[2]) + sa(*a[3])
        v *= g
        v += sq(*a[0]) + sq(*a[1]) + sq(*a[2]) + sq(*a[3])
        v *= q
        return v

    def rb(GR, GB, corners: bool = True):
        aR, aB = _slope(GR, R, r, e), _slope(GB, B, r, e)
        sR, sB = (_shifter(aR), _shifter(R - aR * GR)), (_shifter(aB), _shifter(B - aB * GB))
        R_gr, R_gb = two(sR, (0, 0), (0, 1), Gr), two(sR, (0, 0), (1, 0), Gb)
        B_gr, B_gb = two(sB, (-1, 0), (0, 0), Gr), two(sB, (0, -1), (0, 0), Gb)
        if not corners:  # R at B and B at R: not needed to guide the green
            return R_gr, R_gb, None, B_gr, B_gb, None
        R_b = four(sR, ((0, 0), (0, 1), (1, 0), (1, 1)), GB)
        B_r = four(sB, ((-1, -1), (-1, 0), (0, -1), (0, 0)), GR)
        return R_gr, R_gb, R_b, B_gr, B_gb, B_r

    if green_clamp is not None:
        green_clamp(GR, GB)
    R_gr, R_gb, R_b, B_gr, B_gb, B_r = rb(GR, GB, corners=passes == 0)
    for p in range(passes):
        # green at R (B) sites from its 4 green neighbours (2 Gr, 2 Gb), guided by R (B)
        for k, (X, xr, xb) in enumerate(((R, R_gr, R_gb), (B, B_gr, B_gb))):
            a1, a2 = _slope(xr, Gr, r, e), _slope(xb, Gb, r, e)
            s1, s2 = _shifter(a1), _shifter(a2)
            t1, t2 = _shifter(Gr - a1 * xr), _shifter(Gb - a2 * xb)
            # the 4 green neighbours of an R site: Gr left and here, Gb above and here; of a B site:
            # Gr here and below, Gb here and right
            o1, o2 = (((0, -1), (0, 0)), ((-1, 0), (0, 0))) if k == 0 else (((0, 0), (1, 0)), ((0, 0), (0, 1)))
            v = s1(*o1[0]) + s1(*o1[1]) + s2(*o2[0]) + s2(*o2[1])
            v *= X
            v += t1(*o1[0]) + t1(*o1[1]) + t2(*o2[0]) + t2(*o2[1])
            v *= q
            if k == 0:
                GR = v
            else:
                GB = v
        del a1, a2, s1, s2, t1, t2
        if green_clamp is not None:
            green_clamp(GR, GB)
        R_gr, R_gb, R_b, B_gr, B_gb, B_r = rb(GR, GB, corners=p == passes - 1)
    return GR, GB, R_gr, R_gb, R_b, B_gr, B_gb, B_r


def menon_planes(mosaic: np.ndarray, cfa, r0: int, r1: int, *, offset: float | None = None,
                 clamp: bool = True, residual: bool = False) -> np.ndarray:
    """Rows ``r0:r1`` of :func:`demosaic_Menon2007_log` as (3, r1 − r0, W) float32 planes R, G, B.

    Reads rows ``r0 − 17 … r1 + 17`` of ``mosaic`` (:data:`MENON_PAD` + 1; clipped to the image,
    borders reflected about the edge photosite), so chunks computed independently — e.g. in
    parallel threads: OpenCV and numpy release the GIL — tile the image exactly, given the
    same ``offset`` (:func:`log_offset` of the whole mosaic: compute it once and pass it; when
    None it is computed here from the whole ``mosaic``). ``cfa`` is the tile at row 0.
    """
    import cv2

    m = mosaic
    h, w = m.shape
    if offset is None:
        offset = log_offset(m)
    c = np.asarray(cfa, np.uint8).reshape(2, 2)
    (ry, rx), = [(y, x) for y in (0, 1) for x in (0, 1) if c[y, x] == 0]
    n = r1 - r0
    pad = RI_PAD if residual else MENON_PAD
    # pad so that the padded chunk starts on an R photosite and has even sides
    top, left = pad + (r0 - ry) % 2, pad + rx
    bot, right = pad + (top + n + pad) % 2, pad + (left + w + pad) % 2
    a0, a1 = max(0, r0 - top), min(h, r1 + bot)
    P = cv2.copyMakeBorder(np.ascontiguousarray(m[a0:a1], dtype=np.float32), top - (r0 - a0),
                           bot - (a1 - r1), left, right, cv2.BORDER_REFLECT_101)
    off = np.float32(offset)
    L = P + off
    np.maximum(L, off * np.float32(1e-3), out=L)
    cv2.log(L, L)  # OpenCV's SIMD log/exp: ~5× numpy's float32 ones here
    sites = {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}  # RGGB phase → colour
    Lp = {k: np.ascontiguousarray(L[k[0]::2, k[1]::2]) for k in sites}
    del L
    lin = {k: P[k[0]::2, k[1]::2] for k in sites}
    if clamp:
        # the range of all photosites (any colour) in each 5×5 neighbourhood: no interpolated
        # value leaves it (a bright photosite's log-domain colour ratios cannot undershoot the
        # dark background beside it); dilated once more (7×7), a cheap superset of the
        # same-colour contrast test of _clamp_hdr, so most chunks (no HDR edge) skip that test
        k3 = np.ones((3, 3), np.uint8)
        lo5 = cv2.erode(P, k3, iterations=2)
        hi5 = cv2.dilate(P, k3, iterations=2)
        contrast = np.float32(RI_HDR_CONTRAST if residual else HDR_CONTRAST)
        hdr = bool(np.any(cv2.dilate(hi5, k3) > contrast * np.maximum(cv2.erode(lo5, k3), 0)))
        if residual and RI_RANGE_SLACK != 1:
            # the range widened × / ÷ the slack (either sign) where the 5×5 contrast is below the
            # HDR threshold (texture); at HDR edges it stays the photosites' own range
            sl = np.where(hi5 <= contrast * np.maximum(lo5, 0), np.float32(RI_RANGE_SLACK), np.float32(1))
            np.minimum(lo5, lo5 / sl, out=lo5)
            np.maximum(hi5, hi5 * sl, out=hi5)
        if hdr:
            sh = {k: _shifter(np.ascontiguousarray(v)) for k, v in lin.items()}

    def finish(v: np.ndarray, col: int, ph: tuple[int, int]) -> None:
        """log → linear in place, clamped (HDR safety), ≥ 0."""
        cv2.exp(v, v)
        v -= off
        if clamp:
            np.minimum(v, hi5[ph[0]::2, ph[1]::2], out=v)
            np.maximum(v, lo5[ph[0]::2, ph[1]::2], out=v)
            if hdr:
                _clamp_hdr(v, _neighbours(sh, col, ph), contrast)
        np.maximum(v, 0, out=v)  # exp > 0: only the offset's −c could remain

    if not residual:
        GR, GB, R_gr, R_gb, R_b, B_gr, B_gb, B_r = _menon_rggb(Lp[0, 0], Lp[0, 1], Lp[1, 0], Lp[1, 1])
    else:  # "mlri-log": Menon's green, then R, B (and the green once more) by residual interpolation
        GR, GB = _menon_rggb(Lp[0, 0], Lp[0, 1], Lp[1, 0], Lp[1, 1], green_only=True)

        def clamp_green(GR: np.ndarray, GB: np.ndarray) -> None:
            # R and B are guided by the clamped green: its overshoot at an HDR edge would spread
            for v, ph in ((GR, (0, 0)), (GB, (1, 1))):
                finish(v, 1, ph)
                v += off
                np.maximum(v, off * np.float32(1e-3), out=v)
                cv2.log(v, v)

        GR, GB, R_gr, R_gb, R_b, B_gr, B_gb, B_r = _mlri_rggb(Lp[0, 0], Lp[0, 1], Lp[1, 0], Lp[1, 1], GR, GB,
                                                              green_clamp=clamp_green if clamp else None)
    interp = {(1, (0, 0)): GR, (1, (1, 1)): GB, (0, (0, 1)): R_gr, (0, (1, 0)): R_gb, (0, (1, 1)): R_b,
              (2, (0, 1)): B_gr, (2, (1, 0)): B_gb, (2, (0, 0)): B_r}
    res = np.empty((3, n, w), np.float32)
    for (col, ph), v in interp.items():
        finish(v, col, ph)
        _put(res[col], v, ph, top, left)
    for ph, col in sites.items():
        _put(res[col], lin[ph], ph, top, left)
    return res


def _put(dst: np.ndarray, plane: np.ndarray, ph: tuple[int, int], top: int, left: int) -> None:
    """Write the site plane of phase ``ph`` (of the padded chunk) into its photosites of ``dst``."""
    n, w = dst.shape
    s, t = (ph[0] - top) % 2, (ph[1] - left) % 2
    i0, j0 = (s + top) // 2, (t + left) // 2
    dst[s::2, t::2] = plane[i0:i0 + (n - s + 1) // 2, j0:j0 + (w - t + 1) // 2]


#: for colour → phase of an RGGB chunk: the same-colour photosites in its 3×3 neighbourhood,
#: as (site phase, di, dj) with the neighbour at site-plane index (i + di, j + dj)
_NEIGHBOURS = {
    (0, (0, 1)): [((0, 0), 0, 0), ((0, 0), 0, 1)],
    (0, (1, 0)): [((0, 0), 0, 0), ((0, 0), 1, 0)],
    (0, (1, 1)): [((0, 0), 0, 0), ((0, 0), 0, 1), ((0, 0), 1, 0), ((0, 0), 1, 1)],
    (1, (0, 0)): [((0, 1), 0, -1), ((0, 1), 0, 0), ((1, 0), -1, 0), ((1, 0), 0, 0)],
    (1, (1, 1)): [((1, 0), 0, 0), ((1, 0), 0, 1), ((0, 1), 0, 0), ((0, 1), 1, 0)],
    (2, (0, 1)): [((1, 1), -1, 0), ((1, 1), 0, 0)],
    (2, (1, 0)): [((1, 1), 0, -1), ((1, 1), 0, 0)],
    (2, (0, 0)): [((1, 1), -1, -1), ((1, 1), -1, 0), ((1, 1), 0, -1), ((1, 1), 0, 0)],
}


def _neighbours(sh: dict, col: int, ph: tuple[int, int]) -> list[np.ndarray]:
    """The same-colour 3×3 neighbours of phase ``ph`` (:data:`_NEIGHBOURS`) as views of the
    site planes' shifters ``sh`` (phase → :func:`_shifter`)."""
    return [sh[s](di, dj) for s, di, dj in _NEIGHBOURS[col, ph]]


def _clamp_hdr(v: np.ndarray, nb: list[np.ndarray], contrast: float = HDR_CONTRAST) -> None:
    """Clamp ``v`` in place to its same-colour 3×3 neighbours' range where the local contrast
    (the range over the 3×3 block of those neighbourhoods, ≈ the 5×5 same-colour photosites)
    exceeds :data:`HDR_CONTRAST`: at HDR edges (the sun disk, its mirror reflection), where the
    log-domain interpolation could overshoot by the edge's contrast."""
    import cv2

    lo, hi = nb[0], nb[0]
    for q in nb[1:]:
        lo, hi = np.minimum(lo, q), np.maximum(hi, q)
    k = np.ones((3, 3), np.uint8)
    lo5 = cv2.erode(lo, k, borderType=cv2.BORDER_REPLICATE)
    hi5 = cv2.dilate(hi, k, borderType=cv2.BORDER_REPLICATE)
    hdr = hi5 > np.float32(contrast) * np.maximum(lo5, np.float32(0))
    np.copyto(v, np.minimum(np.maximum(v, lo), hi), where=hdr)


def demosaic_Menon2007_log(mosaic: np.ndarray, cfa, *, rows: int = 256, clamp: bool = True,
                           offset: float | None = None, threads: int | None = 1,
                           residual: bool = False) -> np.ndarray:
    """Menon 2007 (DDFAPD) in the log domain, with a soft green decision and the HDR clamp —
    the default (:data:`DEFAULT_METHOD`, docs/hdr.md "Demosaicing").

    The mosaic is demosaiced as ``log(x + c)`` (``c`` = :func:`log_offset`, 10⁻³ of the median
    photosite), then ``exp(·) − c``: colour *differences* in the log domain are colour
    *ratios*, so Menon's colour-difference interpolation becomes the constant-hue assumption
    (texture = albedo × shading is multiplicative), and the method is exactly
    scale-equivariant (``f(kx) = k f(x)`` up to the offset, which scales too) and can never
    go negative. Where the local contrast exceeds :data:`HDR_CONTRAST` (the sun, its mirror
    reflection, a shadow edge) each interpolated value is clamped to its 3×3 same-colour
    neighbours' range, so a 10⁵ edge does not ring. Measured photosites are kept exactly.

    Parameters
    ----------
    mosaic : (H, W) float32 — one value per photosite (linear, any range; HDR)
    cfa : (2, 2) — colour of the top-left tile, 0 = R, 1 = G, 2 = B
    rows : int — rows per chunk (:func:`menon_planes`)
    clamp : bool — the HDR clamp
    offset : float, optional — the log offset (default :func:`log_offset` of ``mosaic``)
    threads : int, optional — chunks in parallel threads (1: serial; None: the cores)
    residual : bool — R and B (and the green once more) by residual interpolation
        (:func:`demosaic_MLRI_log`, "mlri-log")

    Returns
    -------
    (H, W, 3) float32, channels R, G, B (camera colour)

    References
    ----------
    - D. Menon, S. Andriani, G. Calvagno, "Demosaicing with directional filtering and a
      posteriori decision", IEEE Trans. Image Processing 16(1), 2007, doi:10.1109/TIP.2006.884928.
    - I. Pekkucuksen, Y. Altunbasak, "Gradient based threshold free color filter array
      interpolation", ICIP 2010 (the soft directional weights).
    """
    m, c = _check(mosaic, cfa)
    h, w = m.shape
    off = log_offset(m) if offset is None else offset
    out = np.empty((h, w, 3), np.float32)
    rows = max(2, rows - rows % 2)

    def band(r0: int) -> None:
        r1 = min(h, r0 + rows)
        planes = menon_planes(m, c, r0, r1, offset=off, clamp=clamp, residual=residual)
        for col in range(3):
            out[r0:r1, :, col] = planes[col]

    from calibrate.merge import _map

    _map(band, range(0, h, rows), threads)
    return out


def demosaic_MLRI_log(mosaic: np.ndarray, cfa, *, rows: int = 256, clamp: bool = True,
                      offset: float | None = None, threads: int | None = 1) -> np.ndarray:
    """Menon 2007's green in the log domain, then R and B by minimized-Laplacian residual
    interpolation and one adaptive-residual-interpolation pass (:func:`_mlri_rggb`), with the
    HDR clamps of :func:`demosaic_Menon2007_log` ("mlri-log", docs/hdr.md "Demosaicing").

    Same parameters and guarantees as :func:`demosaic_Menon2007_log` (scale-equivariant, never
    negative, measured photosites kept, chunks tile exactly), with :data:`RI_PAD` rows of context.

    References
    ----------
    - D. Kiku, Y. Monno, M. Tanaka, M. Okutomi, "Minimized-Laplacian residual interpolation for
      color image demosaicking", Proc. SPIE 9023, 2014, doi:10.1117/12.2038425.
    - Y. Monno, D. Kiku, M. Tanaka, M. Okutomi, "Adaptive residual interpolation for color image
      demosaicking", ICIP 2015, doi:10.1109/ICIP.2015.7351401.
    - D. Menon, S. Andriani, G. Calvagno, IEEE TIP 16(1), 2007, doi:10.1109/TIP.2006.884928.
    """
    return demosaic_Menon2007_log(mosaic, cfa, rows=rows, clamp=clamp, offset=offset, threads=threads, residual=True)


#: demosaicing methods by name (``calibrate hdr --demosaic NAME``): whole-image functions
#: ``f(mosaic, cfa) → (H, W, 3)``
METHODS = {
    "mlri-log": demosaic_MLRI_log,
    "menon-log": demosaic_Menon2007_log,
    "hue": demosaic_hue_Cok1987,
    "malvar": demosaic_Malvar2004,
    "bilinear": demosaic_bilinear,
}
#: the default method of ``calibrate hdr`` / ``calibrate session``: "hue" (the fastest);
#: "menon-log" is more accurate (docs/hdr.md "Demosaicing") but costs ≈ 2× the CPU
DEFAULT_METHOD = "hue"
#: the methods with a chunked form (:func:`demosaic_planes`): the choices of ``--demosaic``
CHUNKED = ("hue", "menon-log", "mlri-log")
#: the chunked methods that work in the log domain (pass each chunk the same :func:`log_offset`)
LOG_METHODS = ("menon-log", "mlri-log")
#: what each chunked method is, for the EXR header's ``demosaic`` attribute
DESCRIPTIONS = {
    "menon-log": ("Menon 2007 DDFAPD in the log domain (colour ratios), soft green decision, HDR clamp "
                  f"above {HDR_CONTRAST:g}x local contrast"),
    "mlri-log": ("Menon 2007 green in the log domain, R and B by minimized-Laplacian residual interpolation "
                 f"(Kiku 2014) with {RI_PASSES} adaptive-residual pass (Monno 2015), HDR clamp above "
                 f"{HDR_CONTRAST:g}x local contrast"),
    "hue": ("green: Malvar-He-Cutler 2004 (clamped); R, B: smooth hue transition, Cok 1987 "
            "(bilinear colour-ratio interpolation)"),
}


def demosaic(mosaic: np.ndarray, cfa, method: str = "menon-log") -> np.ndarray:
    """Demosaic with the named method (:data:`METHODS`; default the most accurate, "menon-log")
    → (H, W, 3) float32 camera RGB."""
    if method not in METHODS:
        raise DemosaicError(f"unknown demosaicing method {method!r} (expected one of {', '.join(METHODS)})")
    return METHODS[method](mosaic, cfa)


def demosaic_planes(mosaic: np.ndarray, cfa, r0: int, r1: int, *, method: str = DEFAULT_METHOD,
                    offset: float | None = None) -> np.ndarray:
    """Rows ``r0:r1`` as (3, r1 − r0, W) float32 planes with a chunked method ("menon-log":
    :func:`menon_planes`, "hue": :func:`hue_planes`): the HDR pipeline's entry. Chunks are
    independent (run them in parallel threads) and tile the image exactly; for "menon-log"
    pass the same ``offset`` (:func:`log_offset` of the whole mosaic, computed once) to each."""
    if method in LOG_METHODS:
        return menon_planes(mosaic, cfa, r0, r1, offset=offset, residual=method == "mlri-log")
    if method == "hue":
        return hue_planes(mosaic, cfa, r0, r1)
    raise DemosaicError(f"demosaicing method {method!r} has no chunked form (expected one of {', '.join(CHUNKED)})")
