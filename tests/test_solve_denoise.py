"""solve.denoise: the texel-pooled, surface-smoothed irradiance of the ls update's renders."""

from __future__ import annotations

import numpy as np
import pytest

from solve.denoise import MODES, pool_irradiance, smooth_irradiance


def _grid_pairs(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(w * h).reshape(h, w)
    a = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    b = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    return a, b


def _step_field(w: int = 48, h: int = 48, edge: int = 24, lo: float = 0.3) -> np.ndarray:
    """A sharp sky-occlusion edge: irradiance 1 left of column ``edge``, ``lo`` right of it."""
    x = np.tile(np.arange(w), h)
    return np.where(x < edge, 1.0, lo)[:, None] * np.array([1.0, 0.9, 0.8])


def test_pool_is_the_share_weighted_mean():
    # two photos see texels 0 and 1; pixel 0 of photo B straddles them 0.75 / 0.25
    col_a, pix_a, share_a = np.array([0, 1]), np.array([0, 1]), np.array([1.0, 1.0])
    irr_a = np.array([[2.0, 2.0, 2.0], [4.0, 4.0, 4.0]])
    col_b, pix_b, share_b = np.array([0, 1, 1]), np.array([0, 0, 1]), np.array([0.75, 0.25, 1.0])
    irr_b = np.array([[3.0, 3.0, 3.0], [6.0, 6.0, 6.0]])
    use = np.array([True, True])
    irr, W = pool_irradiance([(col_a, pix_a, share_a, irr_a, use), (col_b, pix_b, share_b, irr_b, use)], 2)
    assert W == pytest.approx([1.75, 2.25])
    assert irr[0, 0] == pytest.approx((2.0 + 0.75 * 3.0) / 1.75)
    assert irr[1, 0] == pytest.approx((4.0 + 0.25 * 3.0 + 6.0) / 2.25)
    # a pixel that may not be pooled adds nothing
    I2, W2 = pool_irradiance([(col_a, pix_a, share_a, irr_a, np.array([True, False]))], 2)
    assert W2 == pytest.approx([1.0, 0.0]) and I2[1, 0] == 0.0


def test_smoothing_cuts_noise_and_keeps_a_sharp_occlusion_edge():
    w = h = 48
    truth = _step_field(w, h)
    rng = np.random.default_rng(3)
    noisy = truth * (1 + 0.15 * rng.standard_normal(truth.shape))
    W = np.ones_like(truth)
    pa, pb = _grid_pairs(w, h)
    out = smooth_irradiance(noisy, W, pa, pb, 2.0)
    x = np.tile(np.arange(w), h)
    inner = (np.abs(x - 23.5) > 4) & (x > 2) & (x < w - 3)
    rel_raw = noisy / truth - 1
    rel = out / truth - 1
    # the noise: at least halved away from the edge (raw 15 % per texel)
    assert np.sqrt(np.mean(rel[inner] ** 2)) < 0.5 * np.sqrt(np.mean(rel_raw[inner] ** 2))
    # the edge is kept: the two columns next to it are unbiased within 3 % (48 rows each)
    for col in (23, 24):
        assert abs(float(np.mean(rel[x == col]))) < 0.03, col
    # without the range term the same membrane blurs the edge (what the range term is for)
    blurred = smooth_irradiance(noisy, W, pa, pb, 2.0, edge_k=float("inf"))
    assert float(np.mean(blurred[x == 24] / truth[x == 24] - 1)) > 0.15


def test_smoothing_never_crosses_a_missing_pair_and_leaves_no_evidence_alone():
    w = h = 16
    truth = _step_field(w, h, edge=8, lo=0.5)
    pa, pb = _grid_pairs(w, h)
    x = np.tile(np.arange(w), h)
    cut = ~(((x[pa] == 7) & (x[pb] == 8)))  # a crease between columns 7 and 8: no pairs across it
    W = np.ones_like(truth)
    out = smooth_irradiance(truth, W, pa[cut], pb[cut], 4.0, edge_k=float("inf"))
    assert np.allclose(out, truth, rtol=1e-5)  # a noise-free field with its edge on the crease is unchanged
    assert np.array_equal(smooth_irradiance(truth, W, pa, pb, 0.0), truth)
    assert MODES == ("off", "pool", "smooth")
