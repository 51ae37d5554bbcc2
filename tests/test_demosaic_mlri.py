"""``mlri-log`` (calibrate.demosaic.demosaic_MLRI_log): menon-log's green, R and B by
minimized-Laplacian residual interpolation and one adaptive-residual pass — against a
full-resolution formulation of the same arithmetic (masks over the whole image; no package
implements MLRI), analytic images (a channel whose contrast is not the green's, a zone plate,
constant-hue edges), HDR safety (a 10⁵ sun), scale equivariance, the four Bayer phases, chunk
tiling, noise below black, and a real HDR panorama mosaicked (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

import calibrate.demosaic as D
from calibrate.demosaic import demosaic, demosaic_MLRI_log, demosaic_planes, log_offset, menon_planes
from test_demosaic import PATTERNS, REAL, _conv, menon_reference, mosaic_of, rel_err, zone_plate

M = "mlri-log"


# -- the full-resolution formulation ---------------------------------------------------------------

def _box(x: np.ndarray, r: int) -> np.ndarray:
    import cv2

    return cv2.boxFilter(x.astype(np.float32), cv2.CV_32F, (2 * r + 1, 2 * r + 1), normalize=False,
                         borderType=cv2.BORDER_REFLECT_101)


def mlri_reference(P: np.ndarray, cfa, passes: int = D.RI_PASSES, r: int = D.RI_RADIUS,
                   eps: float = D.RI_EPS) -> np.ndarray:
    """MLRI + ARI passes on the log mosaic ``P`` at full resolution: the slope of each sample
    lattice from its step-2 Laplacians over (4r+1)² windows of its own samples, averaged over
    its samples' windows, spread to the other sites by the bilinear kernel of the lattice with
    the residual; the green from Menon 2007 (:func:`test_demosaic.menon_reference`)."""
    h, w = P.shape
    col = np.tile(np.asarray(cfa).reshape(2, 2), (h // 2, w // 2))
    Rm, Gm, Bm = col == 0, col == 1, col == 2
    r_row = np.broadcast_to(Rm.any(1)[:, None], P.shape)
    Grm, Gbm = Gm & r_row, Gm & ~r_row
    G = menon_reference(P, cfa, passes=D.REFINE_PASSES, eps=D.SOFT_EPS)[..., 1]
    lap = np.zeros((5, 5), np.float32)
    lap[2, 2], lap[0, 2], lap[4, 2], lap[2, 0], lap[2, 4] = 4, -1, -1, -1, -1
    k_rb = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4
    k_g = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], np.float32) / 4
    R2 = 2 * r  # the window's radius in photosites

    def slope(g, p, m):
        mf = m.astype(np.float32)
        dg, dp = _conv(g * mf, lap) * mf, _conv(p * mf, lap) * mf
        n = np.maximum(_box(mf, R2), 1)
        a = (_box(dg * dp, R2) / n) / (_box(dg * dg, R2) / n + np.float32(eps)) * mf
        return _box(a, R2) / n * mf

    def rb(G):
        out = []
        for m in (Rm, Bm):
            a = slope(G, P, m)
            q = (P - a * G) * m
            out.append(np.where(m, P, _conv(a, k_rb) * G + _conv(q, k_rb)))
        return out

    R, B = rb(G)
    for _ in range(passes):
        new = G.copy()
        for X, m in ((R, Rm), (B, Bm)):
            a = slope(X, G, Grm) + slope(X, G, Gbm)
            q = (G - a * X) * Gm
            new = np.where(m, _conv(a, k_g) * X + _conv(q, k_g), new)
        G = new
        R, B = rb(G)
    return np.dstack([R, G, B]).astype(np.float32)


@pytest.mark.parametrize("name", list(PATTERNS))
def test_site_planes_equal_the_full_resolution_formulation(name):
    rng = np.random.default_rng(3)
    m = (rng.random((140, 148)) * 10 + 0.5).astype(np.float32)
    off = log_offset(m)
    ref = np.exp(mlri_reference(np.log(m + np.float32(off)), PATTERNS[name])) - off
    out = demosaic_MLRI_log(m, PATTERNS[name], clamp=False)
    b = D.RI_PAD + 2  # the borders differ (edge replication of site planes); the interior must not
    assert np.max(np.abs(out / ref - 1)[b:-b, b:-b]) < 1e-4


# -- analytic images ------------------------------------------------------------------------------

def test_a_channel_with_its_own_contrast():
    """R ∝ G^0.5 (log contrast half the green's: not constant hue), B ∝ G: the regressed slope
    follows R, menon-log's colour difference (slope 1) cannot. Both log methods lose to the
    linear ``hue`` here (R p90 3.1 %, G 1.2 %): the green's log-domain colour differences are
    not flat either — the limit docs/hdr.md gives for strongly saturated scenes."""
    h, w = 96, 96
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(0.8 * np.sin(2 * np.pi * (0.06 * x + 0.03 * y)) * np.cos(2 * np.pi * 0.05 * y))
    img = np.dstack([0.7 * g ** 0.5, g, 0.4 * g]).astype(np.float32)
    m = mosaic_of(img, PATTERNS["RGGB"])
    e = np.percentile(rel_err(demosaic(m, PATTERNS["RGGB"], M), img, b=12), 90, axis=(0, 1))
    e_menon = np.percentile(rel_err(demosaic(m, PATTERNS["RGGB"], "menon-log"), img, b=12), 90, axis=(0, 1))
    # measured p90 R/G/B: 3.6 / 3.8 / 4.9 % (menon-log 8.3 / 4.1 / 6.9 %)
    assert e[0] < 0.55 * e_menon[0], (e, e_menon)
    assert e[1] < e_menon[1] and e[2] < 0.8 * e_menon[2], (e, e_menon)


@pytest.mark.parametrize("name", list(PATTERNS))
def test_zone_plate_below_nyquist(name):
    img = zone_plate(128, 160, fmax=0.3)
    m = mosaic_of(img, PATTERNS[name])
    e = rel_err(demosaic(m, PATTERNS[name], M), img)
    e_menon = rel_err(demosaic(m, PATTERNS[name], "menon-log"), img)
    # measured: median ≤ 0.05 %, p90 within 10 % of menon-log's (2.8 %)
    assert np.median(e) < 0.005 and np.percentile(e, 90) < 0.05
    assert np.percentile(e, 90) < 1.15 * np.percentile(e_menon, 90)


@pytest.mark.parametrize("angle", [0.0, 90.0, 30.0])
def test_constant_hue_edges(angle):
    h, w = 64, 64
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    t = np.radians(angle)
    s = (x - w / 2) * np.cos(t) + (y - h / 2) * np.sin(t)
    lum = 1 + 3 / (1 + np.exp(-s / 0.6))
    img = (lum[..., None] * np.array([0.5, 1.0, 0.8])).astype(np.float32)
    out = demosaic(mosaic_of(img, PATTERNS["GRBG"]), PATTERNS["GRBG"], M)
    assert np.percentile(rel_err(out, img), 99) < 0.05
    ratio = (out[..., 0] / out[..., 1])[8:-8, 8:-8]
    assert np.max(np.abs(ratio / 0.5 - 1)) < 0.05


# -- HDR clamp, chunks (the sun, scale, phase and dark-photosite tests run for every log method in
# test_demosaic.py) -------------------------------------------------------------

def test_without_the_clamp_the_log_domain_would_overshoot():
    m = np.ones((32, 32), np.float32)
    m[14:19, 14:19] = 1e5
    assert demosaic_MLRI_log(m, PATTERNS["RGGB"], clamp=False).max() > 2e5
    assert demosaic_MLRI_log(m, PATTERNS["RGGB"]).max() <= 1e5 * (1 + 1e-6)


def test_chunks_tile_the_image_exactly():
    img = zone_plate(150, 70, fmax=0.4)
    m = mosaic_of(img, PATTERNS["GBRG"])
    off = log_offset(m)
    whole = menon_planes(m, PATTERNS["GBRG"], 0, 150, offset=off, residual=True)
    cuts = [0, 1, 8, 31, 32, 57, 120, 150]
    parts = np.concatenate([demosaic_planes(m, PATTERNS["GBRG"], a, b, method=M, offset=off)
                            for a, b in zip(cuts, cuts[1:])], axis=1)
    assert np.array_equal(whole, parts)
    threaded = demosaic_MLRI_log(m, PATTERNS["GBRG"], rows=16, threads=3)
    assert np.array_equal(np.moveaxis(whole, 0, -1), threaded)


def test_registered():
    assert M in D.METHODS and M in D.CHUNKED and M in D.LOG_METHODS and M in D.DESCRIPTIONS
    m = np.arange(16, dtype=np.float32).reshape(4, 4) + 1
    assert demosaic(m, PATTERNS["RGGB"], M).shape == (4, 4, 3)


@pytest.mark.skipif(not (REAL / "city.exr").exists(), reason="real HDR fixture absent")
def test_real_hdr_panorama():
    """Blender's city.exr (a real HDR capture, its sun at 3.4·10⁴), mosaicked: R and B better
    than menon-log's, green within 15 % of it, and within the image's range."""
    from calibrate.exr import read_exr

    img, _ = read_exr(REAL / "city.exr")
    img = np.maximum(img[..., :3].astype(np.float32), 0)
    m = mosaic_of(img, PATTERNS["RGGB"])
    t = img[8:-8, 8:-8]
    ok = t.min(-1) > 0.02 * np.median(t.mean(-1))
    p90 = {}
    for k in (M, "menon-log"):
        out = demosaic(m, PATTERNS["RGGB"], k)
        e = (np.abs(out[8:-8, 8:-8] - t) / np.maximum(t, 1e-9))[ok]
        p90[k] = np.percentile(e, 90, axis=0)
        assert out.min() >= 0 and out.max() <= m.max() * (1 + 1e-6)
    # measured p90 R/G/B: 4.4 / 2.3 / 5.9 % (menon-log 4.8 / 2.1 / 6.4 %)
    assert p90[M][0] < p90["menon-log"][0] and p90[M][2] < p90["menon-log"][2], p90
    assert p90[M][1] < 1.15 * p90["menon-log"][1], p90
