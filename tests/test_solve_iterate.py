"""The reflectance iteration against ground truth (the corner scene of test_solve_support).

Photos: 3 viewpoints × (2 sunny lightings + 1 overcast), rendered at ground-truth quality
(disk sun, 128 spp, max depth 16, nearest-filtered true albedo); the solver renders with a
``directional`` sun, 64 spp (no inverse crime).

- accuracy: median / p90 relative error on texels with confidence > 0, coverage of the
  texels the cameras see;
- GI matters: a direct-light-only solve (max_depth 2) is far worse in the inside corners;
- no drift with spp: the converged albedo at 16 spp agrees with 64 spp;
- the weights help: with photos misregistered by 1 px, the boundary falloff lowers the error
  on the texels near occlusion and shadow boundaries.
"""

from __future__ import annotations

import numpy as np
import pytest

from test_solve_support import (build_corner, corner_cameras, corner_lightings, rel_error,
                                write_scene)

W, H = 80, 60


@pytest.fixture(scope="module")
def corner_scene(tmp_path_factory, mitsuba_variant):
    tmp = tmp_path_factory.mktemp("corner")
    corner = build_corner(tmp)
    path = write_scene(tmp, corner, corner_cameras(W, H), corner_lightings(), spp=128)
    from solve.io import load_scene_json

    return corner, load_scene_json(path)


@pytest.fixture(scope="module")
def gi_solve(corner_scene):
    from solve.iterate import SolveSettings, solve_albedo

    corner, inp = corner_scene
    return solve_albedo(inp, SolveSettings(iterations=8, spp=64))


def visible_texels(corner, inp) -> np.ndarray:
    """Texels any camera ray (4×4 per pixel, no weights) hits on a front face."""
    from solve.raycast import cast_photo_rays
    from solve.splat import texel_kernel

    vis = np.zeros(corner.tex_w * corner.tex_h, dtype=bool)
    seen_cams = set()
    for ph in inp.photos:
        key = ph.camera.world_from_camera.tobytes()
        if key in seen_cams:
            continue
        seen_cams.add(key)
        hits = cast_photo_rays(inp.mesh_path, ph.camera, None, rays_per_axis=4, seed=1)
        idx, _ = texel_kernel(hits.uv[hits.front], corner.tex_w, corner.tex_h)
        vis[idx.ravel()] = True
    return vis.reshape(corner.tex_h, corner.tex_w)


def inside_corner_texels(corner) -> np.ndarray:
    """Texels within 0.4 m of an inside corner of the floor and the two walls."""
    p, f = corner.texel_pos, corner.face_of_texel
    return (((f == 0) & ((p[..., 2] < 0.4) | (p[..., 0] < 0.4)))
            | ((f == 1) & ((p[..., 1] < 0.4) | (p[..., 0] < 0.4)))
            | ((f == 2) & ((p[..., 1] < 0.4) | (p[..., 2] < 0.4))))


def test_solved_albedo_matches_truth(corner_scene, gi_solve):
    corner, inp = corner_scene
    r = gi_solve
    seen = r.confidence > 0
    err = rel_error(r.albedo, corner.albedo, seen)
    med, p90 = float(np.median(err)), float(np.percentile(err, 90))
    assert med < 0.02 and p90 < 0.08, (med, p90)
    vis = visible_texels(corner, inp)
    coverage = (seen & vis).sum() / vis.sum()
    print(f"corner: median {med:.4f} p90 {p90:.4f} coverage {coverage:.3f} iterations {len(r.history) - 1}")
    assert coverage >= 0.90, coverage
    assert not np.any(seen & (corner.face_of_texel < 0)), "gutter texels were 'solved'"
    # it converged: residual fell and then stopped improving, change small
    its = [h for h in r.history if not h.get("final")]
    assert r.converged and its[-1]["residual"] < 0.25 * its[0]["residual"]
    assert its[-1]["change"] < 0.02
    assert np.all((r.albedo >= 0) & (r.albedo <= 1))
    assert r.history[-1].get("final") and r.final_residual < 0.05


def test_unseen_texels_have_zero_confidence_and_are_filled(corner_scene, gi_solve):
    corner, _ = corner_scene
    r = gi_solve
    floor_under_block = (corner.face_of_texel == 0) & (corner.texel_pos[..., 0] > 1.1) \
        & (corner.texel_pos[..., 0] < 1.5) & (corner.texel_pos[..., 2] > 1.05) & (corner.texel_pos[..., 2] < 1.45)
    hidden = (corner.face_of_texel == 7) | floor_under_block  # block's north face, floor under it
    assert hidden.sum() > 20
    assert np.all(r.confidence[hidden] == 0)
    # filled for display (a plausible albedo, not the initial 0.5 everywhere or black)
    assert np.all(r.albedo[hidden] > 0.05) and np.all(np.isfinite(r.albedo))


def test_global_illumination_matters(corner_scene, gi_solve):
    from solve.iterate import SolveSettings, solve_albedo

    corner, inp = corner_scene
    direct = solve_albedo(inp, SolveSettings(iterations=4, spp=64, max_depth=2))
    sel = inside_corner_texels(corner) & (gi_solve.confidence > 0) & (direct.confidence > 0)
    assert sel.sum() > 100
    e_gi = rel_error(gi_solve.albedo, corner.albedo, sel).mean()
    e_direct = rel_error(direct.albedo, corner.albedo, sel).mean()
    print(f"inside corners: GI mean error {e_gi:.4f}, direct-only {e_direct:.4f}")
    # direct-only attributes the inter-reflected light to the albedo: far too bright
    assert e_direct > 5 * e_gi and e_direct > 0.10, (e_gi, e_direct)
    assert np.median(direct.albedo[sel] / corner.albedo[sel]) > 1.1


def test_converged_albedo_does_not_drift_with_spp(corner_scene, gi_solve):
    from solve.iterate import SolveSettings, solve_albedo

    corner, inp = corner_scene
    low = solve_albedo(inp, SolveSettings(iterations=8, spp=16, seed=5))
    sel = (low.confidence > 0) & (gi_solve.confidence > 0)
    ratio = low.albedo[sel] / gi_solve.albedo[sel]
    print(f"spp 16 / spp 64: median {np.median(ratio):.4f} mean {np.mean(ratio):.4f}")
    # noise grows at low spp, but the estimate is not biased by it
    assert abs(np.median(ratio) - 1) < 0.005 and abs(np.mean(ratio) - 1) < 0.005, \
        (np.median(ratio), np.mean(ratio))
    err = rel_error(low.albedo, corner.albedo, sel)
    assert np.median(err) < 0.02


@pytest.mark.slow
def test_no_drift_up_to_256_spp(corner_scene, gi_solve):
    from solve.iterate import SolveSettings, solve_albedo

    corner, inp = corner_scene
    hi = solve_albedo(inp, SolveSettings(iterations=8, spp=256, seed=9))
    sel = (hi.confidence > 0) & (gi_solve.confidence > 0)
    assert abs(np.median(hi.albedo[sel] / gi_solve.albedo[sel]) - 1) < 0.003


@pytest.fixture(scope="module")
def misregistered(tmp_path_factory, mitsuba_variant):
    """Photos rendered with the cameras 1 px to the right of what the solver is told."""
    tmp = tmp_path_factory.mktemp("misreg")
    corner = build_corner(tmp)
    path = write_scene(tmp, corner, corner_cameras(W, H, shift_px=1.0), corner_lightings()[:2],
                       spp=128, cameras_given=corner_cameras(W, H))
    from solve.io import load_scene_json

    return corner, load_scene_json(path)


def test_boundary_falloff_reduces_misregistration_error(misregistered):
    from solve.iterate import SolveSettings, prepare_photo, solve_albedo
    from solve.splat import texel_kernel

    corner, inp = misregistered
    s = SolveSettings(iterations=4, spp=64)
    # texels that some photo sees within the falloff band of an occlusion or shadow edge
    band = np.zeros(corner.tex_w * corner.tex_h, dtype=bool)
    prepared = [prepare_photo(inp, ph, s) for ph in inp.photos]
    for pp in prepared:
        near = pp.hits.front & (pp.maps["f_occ"] * pp.maps["f_shadow"] < 1)
        assert pp.maps["shadow_edge"] is not None and pp.maps["shadow_edge"].any()
        idx, _ = texel_kernel(pp.hits.uv[near], corner.tex_w, corner.tex_h)
        band[idx.ravel()] = True
    band = band.reshape(corner.tex_h, corner.tex_w)
    with_w = solve_albedo(inp, s, prepared=prepared)
    without = solve_albedo(inp, SolveSettings(iterations=4, spp=64, boundary_falloff=False))
    sel = band & (with_w.confidence > 0) & (without.confidence > 0)
    assert sel.sum() > 100
    e_with = rel_error(with_w.albedo, corner.albedo, sel).mean()
    e_without = rel_error(without.albedo, corner.albedo, sel).mean()
    print(f"1 px misregistration, near-boundary texels: falloff {e_with:.4f}, none {e_without:.4f}")
    assert e_with < 0.8 * e_without, (e_with, e_without)


def test_surface_neighbours_stay_on_one_face(corner_scene):
    """The ls prior's texel pairs (solve.smooth): atlas neighbours on the same face only."""
    from solve.raycast import cast_photo_rays
    from solve.smooth import surface_neighbours

    corner, inp = corner_scene
    hits = [cast_photo_rays(inp.mesh_path, ph.camera, None, rays_per_axis=2, seed=3)
            for ph in inp.photos[:3]]
    a, b = surface_neighbours(hits, corner.tex_w, corner.tex_h)
    face = corner.face_of_texel.ravel()
    assert len(a) > 200
    assert np.all(face[a] >= 0) and np.all(face[b] >= 0)
    assert np.all(face[a] == face[b]), "a pair crosses a chart border"
    # and it finds most same-face neighbour pairs the photos see
    grid = np.arange(corner.tex_w * corner.tex_h).reshape(corner.tex_h, corner.tex_w)
    ga = np.concatenate([grid[:, :-1].ravel(), grid[:-1, :].ravel()])
    gb = np.concatenate([grid[:, 1:].ravel(), grid[1:, :].ravel()])
    hit = np.zeros(corner.tex_w * corner.tex_h, dtype=bool)
    hit[a] = hit[b] = True
    same = (face[ga] == face[gb]) & (face[ga] >= 0) & hit[ga] & hit[gb]
    assert len(a) >= 0.9 * same.sum(), (len(a), same.sum())


@pytest.mark.parametrize("estimator", ["pooled", "pixel"])
def test_ratio_estimators_still_solve(corner_scene, estimator):
    """The ratio updates (--estimator pooled / pixel) beside the default ls."""
    from solve.iterate import SolveSettings, solve_albedo

    corner, inp = corner_scene
    r = solve_albedo(inp, SolveSettings(iterations=8, spp=64, estimator=estimator))
    seen = r.confidence > 0
    err = rel_error(r.albedo, corner.albedo, seen)
    print(f"corner, {estimator}: median {np.median(err):.4f} p90 {np.percentile(err, 90):.4f}")
    assert np.median(err) < 0.02 and np.percentile(err, 90) < 0.10
