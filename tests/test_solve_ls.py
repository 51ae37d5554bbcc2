"""The footprint least-squares update ("ls", solve.iterate._ls_update) against exact algebra.

A strip of photo pixels, each covering two neighbouring texels with known shares, rendered
as R = e · Σ c·ρ (the model the update assumes) and photographed as P = e · Σ c·ρ_true:

- one ls step recovers ρ_true exactly, also for texels that own only 10% of their pixels;
- the pooled ratio update moves such a texel by only a fraction of its error;
- on pixels that see one texel each, ls and pooled agree (ls generalises pooled);
- the damping keeps a texel with no effective evidence where it was.
"""

from __future__ import annotations

import numpy as np

from solve.iterate import PreparedPhoto, _ls_update
from solve.splat import Footprint


def strip_photo(shares: np.ndarray, e: np.ndarray, rho_true: np.ndarray, n_tex: int,
                weight: float = 1.0) -> PreparedPhoto:
    """Pixel p covers texel p with share shares[p] and texel p+1 with 1 − shares[p]."""
    n_pix = len(shares)
    pix = np.repeat(np.arange(n_pix), 2)
    tex = np.stack([np.arange(n_pix), np.arange(n_pix) + 1], axis=1).ravel()
    c = np.stack([shares, 1 - shares], axis=1).ravel()
    keep = c > 0
    cov = Footprint(pix[keep], tex[keep], c[keep], n_tex)
    fp = Footprint(pix[keep], tex[keep], weight * c[keep], n_tex)
    mix = np.bincount(cov.pixel, weights=cov.weight * rho_true[cov.texel], minlength=n_pix)
    P = (e * mix)[:, None] * np.ones(3)
    ok = np.ones(n_pix, dtype=bool)
    return PreparedPhoto(photo=None, hits=None, footprint=fp, coverage=cov, values=P,
                         pixel_ok=ok, pixel_seen=ok, pixel_full=ok, maps={}, raycast_s=0.0,
                         splat_s=0.0)


def render_of(pp: PreparedPhoto, e: np.ndarray, rho: np.ndarray) -> np.ndarray:
    cov = pp.coverage
    R = np.zeros((len(pp.values), 3))
    for ch in range(3):
        R[:, ch] = e * np.bincount(cov.pixel, weights=cov.weight * rho[cov.texel, ch],
                                   minlength=len(pp.values))
    return R


def pooled_step(pp: PreparedPhoto, R: np.ndarray, rho: np.ndarray) -> np.ndarray:
    fp = pp.footprint
    return rho * fp.texel_sum(pp.values) / np.maximum(fp.texel_sum(R), 1e-30)


def test_one_ls_step_recovers_straddled_texels():
    rng = np.random.default_rng(3)
    n_pix = 40
    n_tex = n_pix + 1
    truth = rng.uniform(0.05, 0.9, n_tex)
    photos, renders = [], []
    rho = np.full((n_tex, 3), 0.5)
    for k in range(2):  # two photos: n_tex unknowns need more than one strip of n_pix pixels
        shares = rng.uniform(0.1, 0.9, n_pix)
        shares[k::5] = 0.9  # texels 5j+k+1 own only 10% of pixel 5j+k
        e = rng.uniform(0.5, 4.0, n_pix)  # irradiance varies pixel to pixel
        pp = strip_photo(shares, e, truth, n_tex)
        photos.append(pp)
        renders.append(render_of(pp, e, rho))
    ok = [np.ones(n_pix, dtype=bool)] * 2
    new, upd = _ls_update(rho, photos, renders, ok, damping=0.0)
    assert upd.all()
    np.testing.assert_allclose(new[:, 0], truth, rtol=1e-4)
    # the ratio update leaves the texels far from the truth after one step
    fp_num = sum(pp.footprint.texel_sum(pp.values) for pp in photos)
    fp_den = sum(pp.footprint.texel_sum(R) for pp, R in zip(photos, renders))
    pooled = (rho * fp_num / fp_den)[:, 0]
    assert np.median(np.abs(pooled - truth) / truth) > 0.1


def test_ls_equals_pooled_on_single_texel_pixels():
    rng = np.random.default_rng(4)
    n_pix = 30
    n_tex = n_pix + 1
    shares = np.ones(n_pix)  # each pixel sees texel p only
    e = rng.uniform(0.5, 4.0, n_pix)
    truth = rng.uniform(0.05, 0.9, n_tex)
    pp = strip_photo(shares, e, truth, n_tex)
    rho = rng.uniform(0.2, 0.8, (n_tex, 3))
    R = render_of(pp, e, rho) * rng.uniform(0.9, 1.1, (n_pix, 3))  # render noise
    new, upd = _ls_update(rho, [pp], [R], [np.ones(n_pix, dtype=bool)], damping=0.0)
    pooled = np.clip(pooled_step(pp, R, rho), 0, 1)
    np.testing.assert_allclose(new[upd], pooled[upd], rtol=1e-6)
    assert not upd[-1]  # the last texel: no pixel sees it


def test_damping_holds_a_texel_without_evidence():
    n_pix = 10
    n_tex = n_pix + 1
    shares = np.ones(n_pix)
    shares[4] = 1 - 1e-9  # texel 5 owns a 1e-9 sliver of pixel 4 and nothing else
    shares[5] = 0.0  # pixel 5 sees texel 6 only
    e = np.ones(n_pix)
    truth = np.full(n_tex, 0.5)
    pp = strip_photo(shares, e, truth, n_tex)
    rho = np.full((n_tex, 3), 0.5)
    R = render_of(pp, e, rho)
    R[4] *= 1.01  # 1% noise on the sliver's pixel
    new, _ = _ls_update(rho, [pp], [R], [np.ones(n_pix, dtype=bool)], damping=1e-4)
    assert abs(new[5, 0] - 0.5) < 0.01  # undamped, the 1% would be amplified 1e9-fold
    assert abs(new[4, 0] - 0.5 / 1.01) < 1e-3
