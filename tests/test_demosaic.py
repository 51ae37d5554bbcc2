"""Demosaicing (calibrate.demosaic): the default log-domain Menon 2007 against analytic images
(colour zone plates below Nyquist, constant-hue edges), against a full-resolution reference
formulation, HDR safety (a 10⁵ sun), scale equivariance, the four Bayer phases, chunk tiling,
and a real HDR panorama mosaicked (skipped when the fixture is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import calibrate.demosaic as D
from calibrate.demosaic import (DEFAULT_METHOD, HDR_CONTRAST, DemosaicError, demosaic, demosaic_hue_Cok1987,
                                demosaic_Menon2007_log, demosaic_planes, log_offset, menon_planes)

PATTERNS = {"RGGB": [[0, 1], [1, 2]], "BGGR": [[2, 1], [1, 0]], "GRBG": [[1, 0], [2, 1]], "GBRG": [[1, 2], [0, 1]]}
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "real" / "hdr" / "blender_world"


def mosaic_of(img: np.ndarray, cfa) -> np.ndarray:
    c = np.asarray(cfa).reshape(2, 2)
    m = np.empty(img.shape[:2], np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            m[dy::2, dx::2] = img[dy::2, dx::2, c[dy, dx]]
    return m


def zone_plate(h: int, w: int, fmax: float) -> np.ndarray:
    """Luminance zone plate (radial chirp, local frequency 0 … ``fmax`` cycles/px at the corner),
    contrast 1 : 3, times a slowly varying hue: (H, W, 3) float32 > 0."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = (y - h / 2) ** 2 + (x - w / 2) ** 2
    k = fmax / np.sqrt((h / 2) ** 2 + (w / 2) ** 2)  # phase π k r² → local frequency k r
    lum = 2 + np.cos(np.pi * k * r2)
    hue = np.stack([0.6 + 0.2 * np.sin(x / 40), np.ones_like(x), 0.5 + 0.2 * np.cos(y / 30)], -1)
    return (lum[..., None] * hue).astype(np.float32)


def rel_err(out: np.ndarray, truth: np.ndarray, b: int = 8) -> np.ndarray:
    return (np.abs(out - truth) / truth)[b:-b, b:-b]


# -- a straightforward full-resolution formulation (the reference for the site-plane code) -------

def _conv(x, k):
    import cv2

    return cv2.filter2D(x, cv2.CV_32F, np.ascontiguousarray(np.asarray(k, np.float32)[::-1, ::-1]),
                        borderType=cv2.BORDER_REFLECT_101)


def menon_reference(P: np.ndarray, cfa, passes: int = 2, eps: float | None = 1e-2) -> np.ndarray:
    """Menon 2007 as colour_demosaicing.demosaicing_CFA_Bayer_Menon2007 writes it (masks over
    the whole image), with the soft green decision (``eps``; None: Menon's hard decision) and
    ``passes`` refining steps, on any plane."""
    h, w = P.shape
    col = np.tile(np.asarray(cfa).reshape(2, 2), (h // 2, w // 2))
    Rm, Gm, Bm = col == 0, col == 1, col == 2
    H5 = [[-0.25, 0.5, 0.5, 0.5, -0.25]]
    KB = [[0.5, 0, 0.5]]
    F3 = [[1 / 3] * 3]

    def hh(x, k):
        return _conv(x, k)

    def vv(x, k):
        return _conv(x, np.asarray(k, np.float32).T)

    GH = np.where(Gm, P, hh(P, H5))
    GV = np.where(Gm, P, vv(P, H5))
    CH = np.where(Gm, 0, P - GH).astype(np.float32)
    CV = np.where(Gm, 0, P - GV).astype(np.float32)
    DH = np.abs(CH - np.pad(CH, ((0, 0), (0, 2)), mode="reflect")[:, 2:]).astype(np.float32)
    DV = np.abs(CV - np.pad(CV, ((0, 2), (0, 0)), mode="reflect")[2:, :]).astype(np.float32)
    k = np.array([[0, 0, 1, 0, 1], [0, 0, 0, 1, 0], [0, 0, 3, 0, 3], [0, 0, 0, 1, 0], [0, 0, 1, 0, 1]], np.float32)
    dH, dV = _conv(DH, k), _conv(DV, k.T)
    M = dV >= dH
    if eps is None:
        G = np.where(M, GH, GV).astype(np.float32)
    else:
        wH, wV = 1 / (dH + eps) ** 2, 1 / (dV + eps) ** 2
        G = np.where(Gm, P, (wH * GH + wV * GV) / (wH + wV)).astype(np.float32)
    R = np.where(Rm, P, 0).astype(np.float32)
    B = np.where(Bm, P, 0).astype(np.float32)
    Rr = np.broadcast_to(Rm.any(1)[:, None], P.shape)
    Br = np.broadcast_to(Bm.any(1)[:, None], P.shape)
    Rc = np.broadcast_to(Rm.any(0)[None, :], P.shape)
    Bc = np.broadcast_to(Bm.any(0)[None, :], P.shape)
    R = np.where(Gm & Rr, G + hh(R, KB) - hh(G, KB), R)
    R = np.where(Gm & Br, G + vv(R, KB) - vv(G, KB), R)
    B = np.where(Gm & Br, G + hh(B, KB) - hh(G, KB), B)
    B = np.where(Gm & Rr, G + vv(B, KB) - vv(G, KB), B)
    R = np.where(Bm, np.where(M, B + hh(R, KB) - hh(B, KB), B + vv(R, KB) - vv(B, KB)), R)
    B = np.where(Rm, np.where(M, R + hh(B, KB) - hh(R, KB), R + vv(B, KB) - vv(R, KB)), B)
    for _ in range(passes):
        RG, BG = R - G, B - G
        G = np.where(Rm, R - np.where(M, hh(RG, F3), vv(RG, F3)), G)
        G = np.where(Bm, B - np.where(M, hh(BG, F3), vv(BG, F3)), G)
        RG, BG = R - G, B - G
        R = np.where(Gm & Br, G + vv(RG, KB), R)
        R = np.where(Gm & Bc, G + hh(RG, KB), R)
        B = np.where(Gm & Rr, G + vv(BG, KB), B)
        B = np.where(Gm & Rc, G + hh(BG, KB), B)
        RB = R - B
        RBh, RBv = hh(RB, F3), vv(RB, F3)
        R = np.where(Bm, B + np.where(M, RBh, RBv), R)
        B = np.where(Rm, R - np.where(M, RBh, RBv), B)
    return np.dstack([R, G, B]).astype(np.float32)


@pytest.mark.parametrize("name", list(PATTERNS))
def test_site_planes_equal_the_full_resolution_formulation(name):
    rng = np.random.default_rng(3)
    m = (rng.random((72, 84)) * 10 + 0.5).astype(np.float32)
    off = log_offset(m)
    ref = np.exp(menon_reference(np.log(m + np.float32(off)), PATTERNS[name], passes=D.REFINE_PASSES)) - off
    out = demosaic_Menon2007_log(m, PATTERNS[name], clamp=False)
    b = D.MENON_PAD + 2  # the reference's borders differ (scipy-style edges); the interior must not
    assert np.max(np.abs(out / ref - 1)[b:-b, b:-b]) < 1e-5


@pytest.mark.parametrize("name", list(PATTERNS))
def test_the_reference_is_colour_demosaicings_menon2007(name):
    """With the hard decision and one refining pass the reference is colour-science's
    implementation (not a dependency: skipped where it is not installed)."""
    cd = pytest.importorskip("colour_demosaicing")
    rng = np.random.default_rng(4)
    m = (rng.random((40, 48)) + 0.2).astype(np.float32)
    ref = cd.demosaicing_CFA_Bayer_Menon2007(m, name)
    ours = menon_reference(m, PATTERNS[name], passes=1, eps=None)
    assert np.allclose(ours[8:-8, 8:-8], ref[8:-8, 8:-8], rtol=1e-4, atol=1e-5)


# -- analytic images ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(PATTERNS))
def test_zone_plate_below_nyquist(name):
    img = zone_plate(128, 160, fmax=0.3)
    m = mosaic_of(img, PATTERNS[name])
    e = rel_err(demosaic(m, PATTERNS[name]), img)
    e_hue = rel_err(demosaic_hue_Cok1987(m, PATTERNS[name]), img)
    # measured: median ≤ 0.05 %, p90 ≤ 2.8 % (hue: 5.4 %); a wrong phase or channel is > 20 %
    assert np.median(e) < 0.005 and np.percentile(e, 90) < 0.05
    assert np.percentile(e, 90) < 0.7 * np.percentile(e_hue, 90)


def test_colour_sine_gratings_below_nyquist():
    """Luminance gratings at 0.1 … 0.4 cycles/px, horizontal, vertical and diagonal, constant hue.

    Exactly 0.25 cycles/px along an axis (the R/B sites' Nyquist rate) is left out: there both
    directions' colour-difference planes are flat, Menon's classifier ties and the soft decision
    averages the two estimates (11 % median error; hue 0.5 %) — a known limit of
    colour-difference classifiers, documented in docs/hdr.md; 0.24 is in."""
    h, w = 96, 96
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    hue = np.array([0.7, 1.0, 0.45])
    # measured p90 (median ≤ 0.12 % in every case): along an axis 0.0 % up to 0.3 cycles/px and
    # 30 % at 0.4; diagonal 3.8 / 7.0 / 10.6 / 19.6 % at 0.1 / 0.2 / 0.24 / 0.3 (hue: 3.5, 17,
    # 23, 47 %; along an axis 1.6 … 94 %). Diagonal 0.4 is beyond the green lattice's diagonal
    # Nyquist rate (0.35) and left out.
    p90 = {(0.1, "d"): 0.038, (0.2, "d"): 0.070, (0.24, "d"): 0.106, (0.3, "d"): 0.196, (0.4, "a"): 0.30}
    for f in (0.1, 0.2, 0.24, 0.3, 0.4):
        for fy, fx in ((0, 1), (1, 0), (0.7071, 0.7071)):
            kind = "d" if fy and fx else "a"
            if (f, kind) == (0.4, "d"):
                continue
            lum = 1.5 + np.cos(2 * np.pi * f * (fy * y + fx * x) + 0.3)
            img = (lum[..., None] * hue).astype(np.float32)
            e = rel_err(demosaic(mosaic_of(img, PATTERNS["RGGB"]), PATTERNS["RGGB"]), img)
            assert np.median(e) < 0.003, (f, fy, fx, np.median(e))
            assert np.percentile(e, 90) < 1.5 * p90.get((f, kind), 0.0) + 0.005, (f, fy, fx, np.percentile(e, 90))


@pytest.mark.parametrize("angle", [0.0, 90.0, 30.0])
def test_constant_hue_edges(angle):
    """A 1 : 4 luminance step of one hue: the ratio interpolation keeps the hue across it."""
    h, w = 64, 64
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    t = np.radians(angle)
    s = (x - w / 2) * np.cos(t) + (y - h / 2) * np.sin(t)
    lum = 1 + 3 / (1 + np.exp(-s / 0.6))  # a sharp (≈ 1 px) edge
    hue = np.array([0.5, 1.0, 0.8])
    img = (lum[..., None] * hue).astype(np.float32)
    out = demosaic(mosaic_of(img, PATTERNS["GRBG"]), PATTERNS["GRBG"])
    e = rel_err(out, img)
    assert np.percentile(e, 99) < 0.05  # measured: ≤ 1.5 %
    ratio = (out[..., 0] / out[..., 1])[8:-8, 8:-8]  # the hue, across the edge
    assert np.max(np.abs(ratio / 0.5 - 1)) < 0.05


# -- HDR safety, scale, phases, chunks -------------------------------------------------------------

#: the log-domain methods' HDR guards: (method, 5×5 range slack, same-colour 3×3 clamp contrast)
LOG_GUARDS = [("menon-log", 1.0, HDR_CONTRAST), ("mlri-log", D.RI_RANGE_SLACK, D.RI_HDR_CONTRAST)]
LOG = [g[0] for g in LOG_GUARDS]


@pytest.mark.parametrize("method, slack, contrast", LOG_GUARDS)
@pytest.mark.parametrize("name", list(PATTERNS))
@pytest.mark.parametrize("shape", ["photosite", "disk"])
def test_sun_of_1e5_no_negatives_no_ringing(name, shape, method, slack, contrast):
    m = np.full((48, 48), 1.0, np.float32)
    if shape == "photosite":
        m[24, 25] = 1e5
    else:
        yy, xx = np.mgrid[0:48, 0:48]
        m[(yy - 23.5) ** 2 + (xx - 24.2) ** 2 < 2.5 ** 2] = 1e5
    out = demosaic(m, PATTERNS[name], method)
    assert np.all(np.isfinite(out)) and out.min() >= 1 - 1e-6
    assert out.max() <= 1e5 * (1 + 1e-6)
    # no ringing: beyond the photosites next to the sun the background is untouched (the
    # log-domain interpolation without its clamps rings 13 % two photosites away)
    import cv2

    dist = cv2.distanceTransform((m <= 1).astype(np.uint8), cv2.DIST_C, 3)
    assert np.max(np.abs(out[dist >= 2] - 1)) < 1e-5
    # next to it, every value lies within the range of the photosites in its 5×5 neighbourhood
    # (mlri-log: widened by its slack below the HDR contrast)
    lo = cv2.erode(m, np.ones((5, 5), np.uint8)) / slack
    hi = cv2.dilate(m, np.ones((5, 5), np.uint8)) * slack
    assert np.all(out >= lo[..., None] * (1 - 1e-6)) and np.all(out <= hi[..., None] * (1 + 1e-6))
    # and where its same-colour neighbours hold the sun, within their 3×3 range (the HDR clamp)
    c = np.asarray(PATTERNS[name])
    col = np.tile(c, (24, 24))
    for ch in range(3):
        for yy, xx in zip(*np.nonzero((dist == 1) & (col != ch))):
            nb = [m[a, b] for a in range(yy - 1, yy + 2) for b in range(xx - 1, xx + 2) if col[a, b] == ch]
            if max(nb) > contrast * min(nb):
                assert min(nb) * (1 - 1e-5) <= out[yy, xx, ch] <= max(nb) * (1 + 1e-5)


def test_without_the_clamp_the_log_domain_would_overshoot():
    """What the clamp is for: unclamped, the log-domain extrapolation at a 10⁵ disk overshoots."""
    m = np.ones((32, 32), np.float32)
    m[14:19, 14:19] = 1e5
    assert demosaic_Menon2007_log(m, PATTERNS["RGGB"], clamp=False).max() > 2e5
    assert demosaic_Menon2007_log(m, PATTERNS["RGGB"]).max() <= 1e5 * (1 + 1e-6)
    assert HDR_CONTRAST <= 16


@pytest.mark.parametrize("method", LOG)
@pytest.mark.parametrize("k", [1e-4, 37.0, 1e5])
def test_scale_equivariance(k, method):
    img = zone_plate(64, 80, fmax=0.35) * np.float32(3.0)
    m = mosaic_of(img, PATTERNS["BGGR"])
    a = demosaic(m, PATTERNS["BGGR"], method)
    b = demosaic((m * np.float32(k)).astype(np.float32), PATTERNS["BGGR"], method)
    assert np.max(np.abs(b / (a * np.float32(k)) - 1)) < 2e-5


@pytest.mark.parametrize("method", LOG)
@pytest.mark.parametrize("name", list(PATTERNS))
def test_phases_keep_samples_and_channels(name, method):
    """Each Bayer phase: measured photosites kept exactly, every channel right (a phase or channel
    mix-up fails by tens of %)."""
    img = zone_plate(64, 64, fmax=0.2)
    m = mosaic_of(img, PATTERNS[name])
    out = demosaic(m, PATTERNS[name], method)
    c = np.tile(np.asarray(PATTERNS[name]), (32, 32))
    for ch in range(3):
        assert np.array_equal(out[..., ch][c == ch], m[c == ch])
        e = rel_err(out[..., ch], img[..., ch])
        assert np.median(e) < 0.01, (name, ch, np.median(e))


def test_chunks_tile_the_image_exactly():
    img = zone_plate(90, 70, fmax=0.4)
    m = mosaic_of(img, PATTERNS["GBRG"])
    off = log_offset(m)
    whole = menon_planes(m, PATTERNS["GBRG"], 0, 90, offset=off)
    cuts = [0, 1, 8, 31, 32, 57, 90]
    parts = np.concatenate([demosaic_planes(m, PATTERNS["GBRG"], a, b, method="menon-log", offset=off)
                            for a, b in zip(cuts, cuts[1:])],
                           axis=1)
    assert np.array_equal(whole, parts)
    threaded = demosaic_Menon2007_log(m, PATTERNS["GBRG"], rows=16, threads=3)
    assert np.array_equal(np.moveaxis(whole, 0, -1), threaded)


@pytest.mark.parametrize("method", LOG)
def test_dark_and_negative_photosites(method):
    """Noise below the black level (≤ 0) does not break the log domain: finite, interpolated
    values ≥ 0 (measured photosites are kept, negative or not), and a flat grey stays grey."""
    rng = np.random.default_rng(5)
    m = (0.02 + 0.05 * rng.standard_normal((40, 40))).astype(np.float32)
    m[:20] = 5.0
    out = demosaic(m, PATTERNS["RGGB"], method)
    site = np.tile(np.asarray(PATTERNS["RGGB"]), (20, 20))[..., None] == np.arange(3)
    assert np.all(np.isfinite(out)) and out[~site].min() >= 0
    assert np.allclose(out[4:16, 4:-4], 5.0, rtol=1e-5)


def test_small_images_and_bad_input():
    m = np.arange(16, dtype=np.float32).reshape(4, 4) + 1
    assert demosaic(m, PATTERNS["RGGB"]).shape == (4, 4, 3)
    with pytest.raises(DemosaicError, match="unknown demosaicing method"):
        demosaic(m, PATTERNS["RGGB"], "vng")
    with pytest.raises(DemosaicError, match="not a Bayer pattern"):
        demosaic(m, [[0, 0], [1, 2]])
    with pytest.raises(DemosaicError, match="no chunked form"):
        demosaic_planes(m, PATTERNS["RGGB"], 0, 4, method="malvar")
    # calibrate's default (the fastest) is "hue"; demosaic() defaults to the most accurate
    assert DEFAULT_METHOD == "hue"
    assert np.array_equal(demosaic_planes(m, PATTERNS["RGGB"], 0, 4), D.hue_planes(m, PATTERNS["RGGB"], 0, 4))


@pytest.mark.skipif(not (REAL / "city.exr").exists(), reason="real HDR fixture absent")
def test_real_hdr_panorama():
    """A real captured HDR panorama (Blender's city.exr, its sun at 3.4·10⁴), mosaicked: the
    default beats the previous default (hue) and stays within the image's range."""
    from calibrate.exr import read_exr

    img, _ = read_exr(REAL / "city.exr")
    img = np.maximum(img[..., :3].astype(np.float32), 0)
    m = mosaic_of(img, PATTERNS["RGGB"])
    out = demosaic(m, PATTERNS["RGGB"])
    hue = demosaic_hue_Cok1987(m, PATTERNS["RGGB"])
    t = img[8:-8, 8:-8]
    ok = t.min(-1) > 0.02 * np.median(t.mean(-1))
    e = (np.abs(out[8:-8, 8:-8] - t) / np.maximum(t, 1e-9))[ok]
    e_hue = (np.abs(hue[8:-8, 8:-8] - t) / np.maximum(t, 1e-9))[ok]
    # measured p90 R/G/B: 4.3 / 2.1 / 6.1 % (hue 7.1 / 3.4 / 8.4 %)
    for ch in range(3):
        assert np.percentile(e[:, ch], 90) < 0.8 * np.percentile(e_hue[:, ch], 90)
    assert out.min() >= 0 and out.max() <= m.max() * (1 + 1e-6)
