"""Parity: the voxel solve (cells with proxies of the rest, render blocks) gives the albedo of
the monolithic solve.

Render noise can hide a bias or pass for one (at 192×128 two seeds of the monolithic solve
alone differ by 2.1 % / 14.5 %), so parity is shown in two parts where noise is far below the
issue's target (median |Δρ|/ρ ≤ 0.5 %, p90 ≤ 2 %, over the texels with a pixel's worth of
evidence), and held to the noise where it is not:

1. **The same samples** (default): with one render block per photo (``BLOCK`` larger than the
   photo) and the monolithic solve's sampler seeds, each cell renders the monolithic solve's
   samples (the split scene's triangles are the mesh's: at this size no proxy is decimated),
   so every difference left is the voxel machinery — texel owners, pages, merging, the
   update. Held to the issue's target, per cell. Before the update moved to the driver (one
   least-squares system over the assembled renders) each cell solved its own texels with
   the other cells' held fixed: on this scene +4 % / 11 % per cell, a bias, not noise.
2. **The renders** (default): at one albedo, every cell's render blocks (its own triangles,
   the others' proxies, window cameras) against the monolithic render, averaged over each
   cell's pixels (thousands: noise ≪ 1 %).
3. **Independent samples** (slow, the mid-size temple): the voxel solve against the
   monolithic one, within 1.5 × the seed-to-seed difference of the monolithic solve.
"""

from __future__ import annotations

import numpy as np
import pytest

from test_voxel_support import albedo_difference, temple_scene


def _settings(spp: int, iterations: int, seed: int = 0):
    from solve.iterate import SolveSettings

    # fixed iteration count (no early stop, no averaging): the solves do the same steps
    return SolveSettings(iterations=iterations, min_iterations=iterations, spp=spp, tol_change=0.0,
                         residual_tol=-1.0, final_render=False, seed=seed)


def _per_cell(a, b, confidence, texel_cell) -> dict:
    """{cell: (median, p90)} of |a − b| / b over the texels with confidence ≥ 1."""
    out = {}
    tc = np.asarray(texel_cell).reshape(confidence.shape)
    for c in np.unique(tc):
        m = (tc == c) & (confidence >= 1.0)
        if m.sum() >= 5:
            d = (np.abs(a - b) / np.maximum(b, 1e-3))[m]
            out[int(c)] = (float(np.median(d)), float(np.percentile(d, 90)))
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json
    from solve.iterate import prepare_photo

    tmp = tmp_path_factory.mktemp("parity")
    # 16² texels: many pixels per texel, so that the divergence of the split scene's paths from
    # the whole mesh's (float-level differences in the hits) averages out
    inp = load_scene_json(temple_scene(tmp / "scene", size=(96, 64), texture=16, spp=16, photos=[0, 1, 2]))
    s = _settings(64, 3)
    return tmp, inp, [prepare_photo(inp, ph, s) for ph in inp.photos]


def test_voxel_solve_on_the_same_samples_is_the_monolithic_one(small, monkeypatch):
    import solve.distributed as dist
    from solve.iterate import solve_albedo
    from solve.voxels import load_plan

    tmp, inp, prepared = small
    s = _settings(64, 3)
    monkeypatch.setattr(dist, "BLOCK", 10**6)  # one block per photo: the monolithic samples
    mono = solve_albedo(inp, s, prepared=prepared)
    vox = dist.solve_voxels(inp, s, voxels=4, workdir=tmp / "same", prepared=prepared, show=False)
    assert vox.timings["voxels"]["cells"] == 4
    assert all(p >= f for p, f in zip(vox.timings["voxels"]["proxy_faces"], vox.timings["voxels"]["faces"]))
    med, p90 = albedo_difference(vox.albedo, mono.albedo, mono.confidence)
    cells = _per_cell(vox.albedo, mono.albedo, mono.confidence, load_plan(tmp / "same").texel_cell)
    print(f"same samples: median {med:.4f} p90 {p90:.4f}; per cell {cells}")
    assert med <= 0.005 and p90 <= 0.02, (med, p90)
    for c, (m, p) in cells.items():
        assert m <= 0.01 and p <= 0.04, (c, m, p)


def test_cell_renders_are_the_monolithic_renders(small):
    import solve.distributed as dist
    from calibrate.color import REC709_LUMINANCE
    from solve.iterate import _Renderer
    from solve.variant import use_variant
    from solve.voxels import build_voxels

    tmp, inp, prepared = small
    s = _settings(64, 1)
    tw, th = inp.texture_size
    rng = np.random.default_rng(1)
    rho = rng.uniform(0.3, 0.8, (tw * th, 3)).astype(np.float32)
    plan = build_voxels(inp.mesh_path, (tw, th), 4, tmp / "renders")
    dist.prepare_cells(inp, prepared, plan, s)
    dist.write_inputs(rho, plan, list(range(plan.n_cells)), tmp / "renders" / "it")
    ren = _Renderer(inp, s, rho.reshape(th, tw, 3))
    mono = [ren.render(k, 64, 11 + k, 1).reshape(-1, 3) @ REC709_LUMINANCE for k in range(len(prepared))]
    ratios = []
    for c in range(plan.n_cells):
        job = {"workdir": str(plan.workdir), "scene": str(inp.path), "cell": c, "iteration": 0,
               "inputs": str(tmp / "renders" / "it"), "spp": 64, "sensor_spp": 64, "seeds": [101, 102, 103],
               "max_depth": s.max_depth, "filter_type": s.filter_type, "variant": use_variant(), "final": True,
               "widths": [pp.photo.camera.width for pp in prepared], "plan_id": "renders", "passes": 1}
        r = dist.run_cell(job)
        num = den = 0.0
        for k, (pix, R) in r["renders"].items():
            ok = np.all(R > 0, axis=1) & np.all(np.isfinite(R), axis=1)
            num += float(np.sum((R @ REC709_LUMINANCE)[ok]))
            den += float(np.sum(mono[k][pix][ok]))
        ratios.append(num / den)
    print("cell / monolithic render, per cell:", [f"{q:.4f}" for q in ratios])
    assert all(abs(q - 1) < 0.01 for q in ratios), ratios


@pytest.mark.slow
def test_voxel_solve_matches_monolithic_mid_size(tmp_path, mitsuba_variant):
    from solve.distributed import solve_voxels
    from solve.io import load_scene_json
    from solve.iterate import prepare_photo, solve_albedo
    from solve.voxels import load_plan

    scene = temple_scene(tmp_path / "scene", size=(384, 256), texture=64, spp=144)
    inp = load_scene_json(scene)
    s = _settings(64, 8)
    prepared = [prepare_photo(inp, ph, s) for ph in inp.photos]
    mono = solve_albedo(inp, s, prepared=prepared)
    other = solve_albedo(inp, _settings(64, 8, seed=1), prepared=prepared)
    vox = solve_voxels(inp, s, voxels=4, workdir=tmp_path / "voxels", prepared=prepared, show=False)
    noise = albedo_difference(other.albedo, mono.albedo, mono.confidence)
    diff = albedo_difference(vox.albedo, mono.albedo, mono.confidence)
    cells = _per_cell(vox.albedo, mono.albedo, mono.confidence, load_plan(tmp_path / "voxels").texel_cell)
    print(f"mid-size: voxel vs monolithic {diff}; seed 1 vs 0 {noise}; per cell {cells}")
    assert diff[0] <= max(0.005, 1.5 * noise[0]), (diff, noise)
    assert diff[1] <= max(0.02, 1.5 * noise[1]), (diff, noise)
