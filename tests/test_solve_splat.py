"""Splat kernels (the adjoint of Mitsuba's texture lookup), footprints, the fill, and the
boundary detection of the weights."""

from __future__ import annotations

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at
from solve.fill import push_pull_fill
from solve.raycast import RayHits
from solve.splat import build_footprint, texel_kernel
from solve.weights import WeightSettings, boundary_falloff, occlusion_boundaries, ray_weights, shadow_boundaries


@pytest.mark.parametrize("filter_type", ["nearest", "bilinear"])
def test_kernel_reproduces_mitsuba_bitmap_lookup(mitsuba_variant, rng, filter_type):
    import mitsuba as mi

    from solve.scene import bitmap_dict

    H, W = 5, 7
    tex = rng.uniform(0.05, 0.95, (H, W, 3)).astype(np.float32)
    t = mi.load_dict(bitmap_dict(tex, filter_type=filter_type))
    uv = rng.uniform(0, 1, (40, 2))
    uv[:4] = [[0.001, 0.002], [0.999, 0.998], [0.5 / W, 0.5 / H], [0.3, 0.999]]  # borders, a centre
    idx, w = texel_kernel(uv, W, H, filter_type)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    mine = np.einsum("nk,nkc->nc", w, tex.reshape(-1, 3)[idx])
    for (u, v), m in zip(uv, mine):
        si = mi.SurfaceInteraction3f()
        si.uv = mi.Point2f(float(u), float(v))
        ref = np.array(t.eval(si), dtype=np.float64).ravel()[:3]
        np.testing.assert_allclose(m, ref, atol=2e-5)


def test_nearest_kernel_texture_convention():
    # internal uv (0, 0) is the corner of row 0 (v up in the file: row 0 is v ≈ 1 there)
    idx, _ = texel_kernel(np.array([[0.01, 0.01], [0.99, 0.01], [0.01, 0.99]]), 4, 3, "nearest")
    assert idx.ravel().tolist() == [0, 3, 2 * 4]


def test_footprint_coalesces_and_sums(rng):
    n = 500
    pixel = rng.integers(0, 20, n)
    uv = rng.uniform(0, 1, (n, 2))
    w = rng.uniform(0, 1, n)
    w[:50] = 0
    fp = build_footprint(pixel, uv, w, 6, 4, "bilinear", rays_per_pixel=4)
    assert len(np.unique(fp.pixel * 24 + fp.texel)) == len(fp.pixel)  # coalesced
    assert fp.weight.sum() == pytest.approx(w.sum() / 4)
    vals = rng.uniform(0, 2, (20, 3))
    naive = np.zeros((24, 3))
    idx, kw = texel_kernel(uv, 6, 4, "bilinear")
    for k in range(n):  # the definition, one ray at a time
        for j in range(4):
            naive[idx[k, j]] += w[k] / 4 * kw[k, j] * vals[pixel[k]]
    np.testing.assert_allclose(fp.texel_sum(vals), naive, rtol=1e-10, atol=1e-12)
    assert fp.texel_sum(vals).dtype == np.float64


def test_push_pull_fill_keeps_known_and_fills_holes(rng):
    img = rng.uniform(0.2, 0.8, (13, 9, 3)).astype(np.float32)
    known = rng.uniform(size=(13, 9)) > 0.7
    out = push_pull_fill(img, known)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[known], img[known])
    assert np.all(out[~known] >= img[known].min() - 1e-6) and np.all(out[~known] <= img[known].max() + 1e-6)
    # a constant known region fills with that constant
    c = push_pull_fill(np.where(known[..., None], 0.4, 0.0), known)
    np.testing.assert_allclose(c, 0.4)


def _plane_hits(step: bool, shadow_col: int | None = None, S: int = 2) -> RayHits:
    """A synthetic sub-ray grid: a tilted plane, optionally with a depth step at column 10."""
    hs, ws = 16, 24
    cam = Camera(ws // S, hs // S, intrinsics(ws // S, hs // S, 60), look_at([0, 0, 5], [0, 0, 0]))
    rng = np.random.default_rng(1)
    jj, ii = np.meshgrid(np.arange(ws, dtype=float), np.arange(hs, dtype=float))
    jj += rng.uniform(0, 1, (hs, ws))  # each sub-ray jittered inside its sub-pixel
    ii += rng.uniform(0, 1, (hs, ws))
    n = np.array([0.0, 0.6, 0.8])
    # points on the plane n·p = 0, parametrised by (jj, ii) — the jitter keeps them on the plane
    e1 = np.array([1.0, 0, 0])
    e2 = np.cross(n, e1)
    p = jj[..., None] * 0.05 * e1 + ii[..., None] * 0.05 * e2
    if step:
        p[:, 10:] += 0.3 * n  # a parallel plane in front: a depth discontinuity
    normal = np.broadcast_to(n, p.shape).astype(np.float32)
    front = np.ones((hs, ws), dtype=bool)
    lit = None
    if shadow_col is not None:
        lit = np.broadcast_to(np.arange(ws) < shadow_col, (hs, ws)).copy()
    return RayHits(cam, S, front, np.zeros((hs, ws, 2), np.float32), normal, p.astype(np.float32),
                   np.ones((hs, ws), np.float32), np.full((hs, ws), 0.8, np.float32), lit, 0.0)


def test_occlusion_boundaries_find_steps_not_planes():
    assert not occlusion_boundaries(_plane_hits(step=False)).any()
    e = occlusion_boundaries(_plane_hits(step=True))
    assert e[:, 9].all() and e[:, 10].all() and e.sum() == 2 * 16


def test_shadow_boundaries_and_falloff():
    h = _plane_hits(step=False, shadow_col=12)
    e = shadow_boundaries(h)
    assert e[:, 11].all() and e[:, 12].all() and e.sum() == 2 * 16
    f = boundary_falloff(e, rays_per_axis=2, width_px=2.0)
    assert np.all(f[:, 11] == 0) and np.all(f[:, 0] == 1)
    # 1 photo pixel (2 sub-rays) away: half weight
    assert f[0, 14] == pytest.approx(0.5)
    w, maps = ray_weights(h, WeightSettings())
    assert np.all(w[:, 12] == 0) and w.max() == pytest.approx(0.8)
    w2, _ = ray_weights(h, WeightSettings(), falloff=False)
    assert np.all(w2 == pytest.approx(0.8))
