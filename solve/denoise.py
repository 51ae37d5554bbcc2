"""A lower-noise render for the "ls" update: its irradiance pooled per texel, then smoothed along the surface.

The ls update (:func:`solve.iterate._ls_update`) reads each pixel's sky and inter-reflection
irradiance off the path-traced render (R_p − sun) / Σ_t c_pt ρ_t, one value per pixel, at the
demo's 16 spp. A noisy render costs twice: the variance of ρ, and a bias (ρ ≈ ΣwP / ΣwR is
biased high by ≈ the relative variance of the pooled denominator, Jensen). For a diffuse
surface the irradiance of a texel does not depend on the view, so every pixel of every photo
under the same lighting that sees a texel measures the same irradiance, and it varies smoothly
over a surface except at creases and occlusion or shadow edges. :func:`denoise_renders`:

1. The renders come from Mitsuba's ``aov`` integrator around the path tracer
   (``SolveSettings.irradiance_denoise`` switches it on in :class:`solve.iterate._Renderer`), so
   each pixel also has A_p, the mean albedo of its first hits, from the same samples. Then
   I′_p = R_p / A_p is the pixel's irradiance with the albedo's pattern inside the pixel divided
   out (not R_p / Σ c ρ: the 2×2 sub-rays' coverage is not the pixel's box, that ratio also
   carries the albedo of the texels the sub-rays missed).
2. **Pool** per lighting (:func:`pool_irradiance`): Ĩ_t = Σ_p f_pt I′_p / Σ_p f_pt over every
   fully-seen pixel (all its sub-rays on front faces) of every photo under that lighting, f_pt
   the footprint's weight (share × cos × the occlusion and shadow falloffs: a pixel across a
   silhouette or a shadow edge, whose I′_p mixes two irradiances, pools nothing).
3. **Smooth** ("smooth", :func:`smooth_irradiance`) with an edge-aware membrane over the surface
   neighbours of :meth:`solve.splat.TexelGeometry.neighbours` (4-neighbours in the atlas that
   are neighbours on the surface: never across a crease > 25° or a depth gap): minimise
   Σ_t W_t (x_t − Ĩ_t)² + strength · W̄ · Σ_ab κ_ab (x_a − x_b)², W_t the pooled weight, W̄ its
   median, κ_ab = exp(−½ (Δ_ab / (k·s_ab))²) a range term that switches a pair off where its
   two values differ by more than the noise explains (s_ab from a robust estimate over the
   pairs, k = :data:`EDGE_K`; two passes, the second's range term on the first's result).
4. Back to pixels: R′_p = A_p · Σ_t c_pt Ĩ_t / Σ_t c_pt where the pixel is whole, valid and its
   texels pooled, and its own R_p is within :data:`PIXEL_K` noise σ of that; R_p elsewhere.

It cuts the renders' noise (tests/test_solve_denoise_render.py) but measured worse on the
albedo than the per-pixel irradiance, at quick and at full size, so it is off by default:
docs/solve.md "Render noise in the update's irradiance".

Public objects: :data:`MODES`, :func:`pool_irradiance`, :func:`smooth_irradiance`,
:func:`denoise_renders`.
"""

from __future__ import annotations

import numpy as np

#: ``SolveSettings.irradiance_denoise``: "off" (the per-pixel I_p), "pool" (texel pooling per
#: lighting), "smooth" (pooling and the edge-aware surface membrane)
MODES = ("off", "pool", "smooth")
#: the range term's width in noise standard deviations (κ = exp(−½ (Δ / (k s))²))
EDGE_K = 2.0
#: a pixel whose render differs from the pooled one by more than this many noise standard
#: deviations keeps its own (an edge inside its texels; pure noise gets there 1 time in 10⁴)
PIXEL_K = 4.0
#: the albedo AOV below which a pixel's irradiance R / A is not formed
ALBEDO_FLOOR = 1e-4
#: Gaussian: median |x| = 0.6745 σ
_MAD = 0.6744897501960817


def pool_irradiance(entries, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Pool per-pixel irradiance into texels: I_t = Σ_p c_pt I_p / Σ_p c_pt.

    Parameters
    ----------
    entries : iterable of (col, pixel, share, irr, use) per photo — ``col`` (M,) compact texel
        of each coverage entry, ``pixel`` (M,) its pixel, ``share`` (M,) its coverage c_pt,
        ``irr`` (P, 3) the pixel's irradiance, ``use`` (P,) bool the pixels that may be pooled
    n : number of compact texels

    Returns
    -------
    (irr_t, W) : (n, 3) and (n,) float64 — the pooled irradiance (0 where W = 0) and its weight Σ c_pt
    """
    num = np.zeros((n, 3))
    den = np.zeros(n)
    for col, pixel, share, irr, use in entries:
        ok = use[pixel]
        if not ok.any():
            continue
        c, p, a = col[ok], pixel[ok], share[ok]
        for ch in range(3):
            num[:, ch] += np.bincount(c, weights=a * irr[p, ch], minlength=n)
        den += np.bincount(c, weights=a, minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den[:, None] > 0, num / den[:, None], 0.0)
    return out, den


def smooth_irradiance(irr_t: np.ndarray, W: np.ndarray, pa: np.ndarray, pb: np.ndarray, strength: float,
                      *, edge_k: float = EDGE_K) -> np.ndarray:
    """The edge-aware surface membrane of the module docstring, per channel.

    Parameters
    ----------
    irr_t, W : (n, 3) — pooled irradiance and its weight (:func:`pool_irradiance`)
    pa, pb : (K,) int — surface-neighbour pairs, compact indices
    strength : the membrane's weight relative to a median texel's evidence (≈ texels² of blur)
    edge_k : the range term's width in noise standard deviations (inf: no range term)

    Returns
    -------
    (n, 3) float64 — the smoothed irradiance (texels with W = 0 and no neighbour with
    evidence stay 0)
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg

    irr_t = np.asarray(irr_t, np.float64)
    W = np.asarray(W, np.float64)
    out = irr_t.copy()
    if strength <= 0 or len(pa) == 0:
        return out
    n = len(irr_t)
    w = W.mean(axis=1)
    both = (w[pa] > 0) & (w[pb] > 0)
    if not both.any():
        return out
    wbar = float(np.median(w[w > 0]))
    unit = np.sqrt(1.0 / np.where(w[pa] > 0, w[pa], np.inf) + 1.0 / np.where(w[pb] > 0, w[pb], np.inf))
    diag_w = sp.diags(w + 1e-9 * wbar)
    guide = irr_t.mean(axis=1)
    # two passes: the range term of the second is taken on the first's (less noisy) result, so a
    # pair across a real edge is told apart from a noisy pair more surely (a one-pass range term
    # lets through the pairs whose noise happens to narrow the edge, and blurs it by a few %)
    for _ in range(2 if np.isfinite(edge_k) else 1):
        kappa = np.ones(len(pa))
        if np.isfinite(edge_k):
            # a pair's relative difference against its noise s_ab = σ √(1/W_a + 1/W_b), σ from the
            # pairs themselves (a median: robust to the real edges among them)
            level = np.maximum(0.5 * (np.abs(guide[pa]) + np.abs(guide[pb])), 1e-30)
            d = np.abs(guide[pa] - guide[pb]) / level
            z = d[both] / unit[both]
            sigma = float(np.median(z)) / _MAD if len(z) else 0.0
            if sigma > 0:
                with np.errstate(invalid="ignore", over="ignore"):
                    kappa = np.where(both, np.exp(-0.5 * (d / (edge_k * sigma * unit)) ** 2), 0.0)
        lam = strength * wbar * kappa
        adj = sp.csr_matrix((lam, (pa, pb)), shape=(n, n))
        adj = adj + adj.T
        A = (diag_w + sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
        pre = sp.diags(1.0 / A.diagonal())
        for ch in range(3):
            sol, _ = cg(A, w * irr_t[:, ch], x0=out[:, ch], M=pre, rtol=1e-8, maxiter=500)
            out[:, ch] = np.maximum(sol, 0.0)
        guide = out.mean(axis=1)
    return out


def denoise_renders(prepared, renders: list[np.ndarray], albedos: list[np.ndarray], r_oks: list[np.ndarray],
                    pairs: tuple[np.ndarray, np.ndarray] | None, mode: str, strength: float = 0.0, *,
                    edge_k: float = EDGE_K, pixel_k: float = PIXEL_K) -> list[np.ndarray]:
    """Each render with its irradiance replaced by the texel-pooled one (module docstring).

    Parameters
    ----------
    prepared : the solve's :class:`solve.iterate.PreparedPhoto` list (coverage, ``pixel_full``,
        the lighting's ``key``)
    renders : per photo, (P, 3) the render R
    albedos : per photo, (P, 3) the render's albedo AOV (the mean albedo of its first hits)
    r_oks : per photo, (P,) bool the render is valid there
    pairs : surface-neighbour pairs (flat texel ids; :meth:`solve.splat.TexelGeometry.neighbours`),
        for "smooth"
    mode : "pool" or "smooth" ("off": the renders are returned as they are)
    strength : the "smooth" membrane's strength
    edge_k : the membrane's range term (:func:`smooth_irradiance`)
    pixel_k : a pixel whose own render differs from the pooled one by more than ``pixel_k`` noise
        standard deviations keeps its own value (a real edge inside its texels)

    Returns
    -------
    per photo, (P, 3) float64: A_p · Ĩ_p where the pixel is whole, valid and its texels pooled,
    else R_p
    """
    if mode == "off" or not prepared:
        return [np.asarray(R, np.float64) for R in renders]
    tex = np.unique(np.concatenate([pp.coverage.texel for pp in prepared]))
    n = len(tex)
    cpairs = None
    if mode == "smooth" and pairs is not None and len(pairs[0]) and n:
        ja = np.minimum(np.searchsorted(tex, pairs[0]), n - 1)
        jb = np.minimum(np.searchsorted(tex, pairs[1]), n - 1)
        ok = (tex[ja] == pairs[0]) & (tex[jb] == pairs[1])
        cpairs = (ja[ok], jb[ok])
    keys: dict = {}
    groups, entries, backs = [], [], []
    for pp, R, A, r_ok in zip(prepared, renders, albedos, r_oks):
        R = np.asarray(R, np.float64)
        A = np.asarray(A, np.float64)
        good = np.all(A > ALBEDO_FLOOR, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            irr = np.where(good[:, None], R / A, 0.0)
        use = pp.pixel_full & r_ok & good & np.all(np.isfinite(irr), axis=1)
        cov, fp = pp.coverage, pp.footprint
        groups.append(keys.setdefault(pp.photo.lighting.key, len(keys)))
        # pooled with the footprint's weights (share × cos × the occlusion/shadow falloffs): a pixel
        # across a silhouette or a shadow edge, whose R / A mixes two irradiances, pools nothing
        entries.append((np.searchsorted(tex, fp.texel), fp.pixel, fp.weight.astype(np.float64), irr, use))
        backs.append((np.searchsorted(tex, cov.texel), cov.pixel, cov.weight.astype(np.float64)))
    pooled = {}
    for g in set(groups):
        irr_t, W = pool_irradiance([e for e, gg in zip(entries, groups) if gg == g], n)
        if cpairs is not None:
            irr_t = smooth_irradiance(irr_t, np.repeat(W[:, None], 3, axis=1), cpairs[0], cpairs[1], strength,
                                  edge_k=edge_k)
        pooled[g] = (irr_t, W > 0)
    out = []
    for R, A, g, (col, pixel, share), e in zip(renders, albedos, groups, backs, entries):
        use = e[4]
        irr_t, known = pooled[g]
        R = np.asarray(R, np.float64)
        n_pix = len(R)
        kc = known[col]
        num = np.stack([np.bincount(pixel, weights=share * kc * irr_t[col, c], minlength=n_pix) for c in range(3)], 1)
        cs = np.bincount(pixel, weights=share, minlength=n_pix)
        missing = np.bincount(pixel, weights=(~kc).astype(np.float64), minlength=n_pix) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            den_r = np.asarray(A, np.float64) * num / cs[:, None]
        ok = use & ~missing & (cs > 0) & np.all(den_r > 0, axis=1)
        # a pixel whose own render disagrees with the pooled one beyond the noise keeps its own
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.abs(R - den_r).sum(axis=1) / den_r.sum(axis=1)
        if ok.any():
            sigma = float(np.median(d[ok])) / _MAD
            ok &= d <= pixel_k * sigma
        out.append(np.where(ok[:, None], den_r, R))
    return out
