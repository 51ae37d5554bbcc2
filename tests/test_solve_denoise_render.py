"""solve.denoise on real renders: the corner scene of test_solve_support (3 views × 3 lightings).

At the true albedo, each photo's 16-spp render is denoised (texel pooling over the photos of
its lighting, then the surface membrane) and compared with a 256-spp render of the same view:
the denoised render is closer to it than the raw one by a margin the render noise cannot give
(a seed's noise changes the rms by < 0.005), and not biased — also next to the inside corner,
where the sky is occluded and the irradiance changes fastest.
"""

from __future__ import annotations

import numpy as np
import pytest

from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene

W, H = 64, 48


@pytest.fixture(scope="module")
def corner_renders(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json
    from solve.iterate import SolveSettings, _Renderer, _surface_pairs, prepare_photos, render_valid

    tmp = tmp_path_factory.mktemp("denoise")
    corner = build_corner(tmp)
    inp = load_scene_json(write_scene(tmp, corner, corner_cameras(W, H), corner_lightings(), spp=16))
    s = SolveSettings(spp=16, irradiance_denoise="smooth")
    prepared, _ = prepare_photos(inp, s)
    ren = _Renderer(inp, s, corner.albedo)
    raw, albedos, oks, refs = [], [], [], []
    for k, pp in enumerate(prepared):
        R = ren.render(k, 16, 100 + k, 1).reshape(-1, 3).astype(np.float64)
        raw.append(R)
        albedos.append(ren.albedos[k])
        oks.append(render_valid(R, pp.pixel_seen, s.weights.noise_floor))
        refs.append(ren.render(k, 256, 2000 + k, 1).reshape(-1, 3).astype(np.float64))
    pairs = _surface_pairs(prepared, corner.tex_w, corner.tex_h)
    return corner, prepared, raw, albedos, oks, refs, pairs


def _errors(prepared, outs, refs):
    rel = []
    for pp, R, ref in zip(prepared, outs, refs):
        m = pp.pixel_full & np.all(ref > 0, axis=1)
        rel.append((R[m] / ref[m] - 1).ravel())
    return np.concatenate(rel)


@pytest.mark.parametrize("mode", ["pool", "smooth"])
def test_denoised_renders_are_closer_to_the_reference(corner_renders, mode):
    from solve.denoise import denoise_renders

    corner, prepared, raw, albedos, oks, refs, pairs = corner_renders
    out = denoise_renders(prepared, raw, albedos, oks, pairs, mode, 2.0)
    e_raw, e_dn = _errors(prepared, raw, refs), _errors(prepared, out, refs)
    rms_raw, rms_dn = np.sqrt(np.mean(e_raw ** 2)), np.sqrt(np.mean(e_dn ** 2))
    # three photos per lighting: pooling cuts the noise where a texel's pixels are whole (the
    # 256-spp reference's own noise, ≈ 2 %, is in both numbers)
    # (measured 0.039 pooled, 0.046 smoothed against 0.074 raw with a 1024-spp reference: the
    # membrane blurs more irradiance detail than it removes noise here — docs/solve.md)
    assert rms_dn < (0.7 if mode == "pool" else 0.75) * rms_raw, (rms_dn, rms_raw)
    # and it is no bias: the mean ratio to the reference within 1 %
    assert abs(float(np.mean(e_dn))) < 0.01


def test_denoise_is_unbiased_next_to_the_inside_corner(corner_renders):
    """The pixels that see the floor within 0.4 m of the walls (3 texels: the sky occluded by
    the walls, the fastest change of irradiance on the floor), over all photos: the denoised
    render's mean ratio to the reference within 2 %."""
    from solve.denoise import denoise_renders

    corner, prepared, raw, albedos, oks, refs, pairs = corner_renders
    out = denoise_renders(prepared, raw, albedos, oks, pairs, "smooth", 2.0)
    p, f = corner.texel_pos, corner.face_of_texel
    near = ((f == 0) & ((p[..., 2] < 0.4) | (p[..., 0] < 0.4))).ravel()
    e_dn, e_raw = [], []
    for pp, R, R0, ref in zip(prepared, out, raw, refs):
        cov = pp.coverage
        sees = np.bincount(cov.pixel, weights=near[cov.texel] * cov.weight, minlength=len(R)) > 0.99
        m = sees & pp.pixel_full & np.all(ref > 0, axis=1)
        e_dn.append((R[m] / ref[m] - 1).ravel())
        e_raw.append((R0[m] / ref[m] - 1).ravel())
    e_dn, e_raw = np.concatenate(e_dn), np.concatenate(e_raw)
    assert len(e_dn) > 100
    assert abs(float(np.mean(e_dn))) < 0.02
    # and no worse than the raw render there (measured 0.067 against 0.076: the membrane keeps
    # the gradient by stopping there, so it also removes less noise)
    assert np.sqrt(np.mean(e_dn ** 2)) < np.sqrt(np.mean(e_raw ** 2))
