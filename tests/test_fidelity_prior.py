"""The confidence-aware membrane prior of the "ls" update (solve.smooth.membrane, issue 15):
a texel with a sliver of evidence is pulled to its surface neighbours, a well-seen texel keeps
what its data say.

A strip of pixels, each covering two neighbouring texels (the algebra of tests/test_solve_ls.py),
renders with 5 % noise; one texel owns 1 % of two pixels (0.02 px of evidence): its
unregularised estimate absorbs the noise of both pixels ×100.
"""

from __future__ import annotations

import numpy as np

from solve.iterate import _ls_update
from solve.smooth import membrane
from test_solve_ls import strip_photo as strip


def test_membrane_is_the_uniform_laplacian_without_evidence():
    pa, pb = np.array([0, 1, 2]), np.array([1, 2, 3])
    L = membrane(pa, pb, 4, 2.0, 0.01).toarray()
    want = 0.02 * np.array([[1, -1, 0, 0], [-1, 2, -1, 0], [0, -1, 2, -1], [0, 0, -1, 1]])
    np.testing.assert_allclose(L, want)
    # evidence raises the weight of the pairs that touch a weakly seen unknown, symmetric, rows sum to 0
    Lw = membrane(pa, pb, 4, 2.0, 0.01, np.array([5.0, 0.0, 5.0, 5.0]), c0=0.1).toarray()
    assert np.allclose(Lw, Lw.T) and np.allclose(Lw.sum(axis=1), 0)
    assert Lw[0, 1] < -1.0 and Lw[2, 3] > -0.03


def test_low_evidence_texel_is_pulled_to_its_neighbours_and_seen_ones_stay():
    rng = np.random.default_rng(7)
    n_pix, n_tex, n_photos = 40, 41, 5
    truth = 0.5 + 0.02 * rng.standard_normal(n_tex)  # one chart: neighbours alike
    geometry = []
    for _ in range(n_photos):
        shares = rng.uniform(0.3, 0.7, n_pix)
        shares[19], shares[20] = 0.97, 0.03  # texel 20: 3 % of pixels 19 and 20 in every photo (0.3 px)
        geometry.append((shares, rng.uniform(1.0, 3.0, n_pix)))
    rho = np.full((n_tex, 3), 0.5)
    pairs = (np.arange(n_tex - 1), np.arange(1, n_tex))
    errs: dict[float, list] = {}
    for trial in range(10):
        photos, renders = [], []
        for shares, e in geometry:
            pp = strip(shares, e, truth, n_tex)
            mix = np.bincount(pp.coverage.pixel, weights=pp.coverage.weight * rho[pp.coverage.texel, 0],
                              minlength=n_pix)
            photos.append(pp)
            renders.append((e * mix)[:, None] * (1 + 0.05 * rng.standard_normal((n_pix, 3))))
        evidence = sum(pp.footprint.texel_weight() for pp in photos)
        ok = [np.ones(n_pix, dtype=bool)] * n_photos
        for low in (0.0, 1.0):
            new, upd = _ls_update(rho, photos, renders, ok, 1e-4, 3e-3, pairs, evidence, low)
            errs.setdefault(low, []).append(np.abs(new - truth[:, None]) / truth[:, None])
    weak = {low: np.median([err[20] for err in v]) for low, v in errs.items()}
    assert weak[1.0] < 0.6 * weak[0.0], weak  # the 0.3 px texel: pulled to its neighbours
    well = np.ones(n_tex, dtype=bool)
    well[[19, 20, 21]] = False  # the weak texel and its two neighbours
    seen = {low: np.median([err[well] for err in v]) for low, v in errs.items()}
    assert seen[1.0] <= seen[0.0] + 0.002, seen  # the texels seen by ≈ 5 px are no worse for it


def _crease_photo(shares, d_sun, sky, rho_true, n_tex, sun):
    """A strip of pixels across a crease: pixel p covers texel p (share s_p, sunlit: the sun's
    cosθ·V/π per unit irradiance d_sun[p]) and texel p + 1 (in shadow); a render is exactly
    Σ_t ρ_t (E_sun d_pt + c_pt I_p) with I_p the sky."""
    from solve.io import Lighting

    pp = strip(shares, np.ones(len(shares)), rho_true, n_tex)
    lit = (pp.coverage.texel == pp.coverage.pixel).astype(np.float64)  # the first texel of each pixel
    pp.sun_share = (lit * pp.coverage.weight * d_sun[pp.coverage.pixel]).astype(np.float32)
    pp.photo = type("Photo", (), {"lighting": Lighting(None, None, sun)})()
    return pp


def _render(pp, rho, sky, sun):
    from solve.iterate import _first_bounce

    direct, mix = _first_bounce(pp, np.repeat(rho[:, None], 3, axis=1))
    return direct + sky[:, None] * mix


def test_sun_split_solves_a_sunlit_and_a_shadowed_texel_in_one_pixel():
    """The sun split (SolveSettings.sun_split): across a crease or a shadow edge one pixel sees a
    sunlit texel and a shadowed one, whose irradiance differs 10×. One irradiance per pixel (the
    plain ls model) mis-assigns the residual between them; the sun's term per sub-ray does not."""
    from rigs.lighting import Sun

    rng = np.random.default_rng(3)
    n_pix, n_tex = 30, 31
    truth = rng.uniform(0.3, 0.8, n_tex)
    sun = Sun((0.3, 0.8, 0.5), (9.0, 8.5, 8.0))
    photos, renders = [], []
    for _ in range(4):
        shares = rng.uniform(0.2, 0.8, n_pix)
        d_sun = rng.uniform(0.1, 0.3, n_pix)
        sky = rng.uniform(0.2, 0.4, n_pix)
        pp = _crease_photo(shares, d_sun, sky, truth, n_tex, sun)
        pp.values = _render(pp, truth, sky, sun).astype(np.float32)
        photos.append((pp, sky))
    rho0 = np.full((n_tex, 3), 0.5)
    ok = [np.ones(n_pix, dtype=bool)] * len(photos)
    renders = [_render(pp, rho0[:, 0], sky, sun) for pp, sky in photos]
    prepared = [pp for pp, _ in photos]
    split, _ = _ls_update(rho0, prepared, renders, ok, 1e-6)
    for pp in prepared:
        pp.sun_share = None
    plain, _ = _ls_update(rho0, prepared, renders, ok, 1e-6)
    err_split = np.abs(split[:, 1] - truth) / truth
    err_plain = np.abs(plain[:, 1] - truth) / truth
    # the split is exact in one step (the sky term does not depend on ρ here); one irradiance
    # per pixel leaves the texels wrong by tens of per cent after the same step
    assert np.median(err_split) < 1e-3, np.median(err_split)
    assert np.median(err_plain) > 0.05, np.median(err_plain)


def test_first_bounce_relights_a_render_with_a_new_albedo():
    """The irradiance window re-lights earlier renders with the current albedo: R = direct + I·mix,
    so a render under ρ_a, split and re-lit with ρ_b, is the render under ρ_b when I (sky and
    inter-reflection) is the same."""
    from rigs.lighting import Sun
    from solve.iterate import _first_bounce

    rng = np.random.default_rng(5)
    n_pix, n_tex = 20, 21
    sun = Sun((0.0, 1.0, 0.0), (5.0, 5.0, 5.0))
    pp = _crease_photo(rng.uniform(0.2, 0.8, n_pix), rng.uniform(0.1, 0.3, n_pix), None,
                       np.full(n_tex, 0.5), n_tex, sun)
    sky = rng.uniform(0.2, 0.4, n_pix)
    rho_a, rho_b = rng.uniform(0.3, 0.8, n_tex), rng.uniform(0.3, 0.8, n_tex)
    Ra = _render(pp, rho_a, sky, sun)
    direct_a, mix_a = _first_bounce(pp, np.repeat(rho_a[:, None], 3, axis=1))
    irr = (Ra - direct_a) / mix_a
    np.testing.assert_allclose(irr, np.repeat(sky[:, None], 3, axis=1), rtol=1e-6)
    direct_b, mix_b = _first_bounce(pp, np.repeat(rho_b[:, None], 3, axis=1))
    np.testing.assert_allclose(direct_b + irr * mix_b, _render(pp, rho_b, sky, sun), rtol=1e-6)
