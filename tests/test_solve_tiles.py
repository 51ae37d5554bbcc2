"""Photos in image tiles (issue 19): the geometry pass and the renders of a photo cut into
tiles smaller than the photo give the same footprint, the same renders and the same solve as
the whole photo, within the jitter of the sub-pixel rays and the render noise; the state kept
per photo is compact; peak RSS is reported; the memory estimate is bounded by the tile.

The corner scene of tests/test_solve_support.py, three 64×48 photos under one sunny
lighting, tile 32 (2 × 2 tiles a photo, seams through the middle of every face).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene

W, H, TILE = 64, 48, 32


@pytest.fixture(scope="module")
def scene(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json

    tmp = tmp_path_factory.mktemp("tiles")
    corner = build_corner(tmp)
    path = write_scene(tmp, corner, corner_cameras(W, H), corner_lightings()[:1], spp=64)
    return corner, load_scene_json(path), path


@pytest.fixture(scope="module")
def passes(scene):
    from solve.iterate import SolveSettings, prepare_photo

    corner, inp, _ = scene
    whole = SolveSettings(iterations=4, spp=16, tile=None)
    tiled = SolveSettings(iterations=4, spp=16, tile=TILE)
    return (whole, [prepare_photo(inp, ph, whole) for ph in inp.photos],
            tiled, [prepare_photo(inp, ph, tiled) for ph in inp.photos])


def test_photo_tiles_partition_the_photo():
    from solve.raycast import padded_window, photo_tiles

    tiles = photo_tiles(70, 45, 32)
    assert len(tiles) == 3 * 2
    cover = np.zeros((45, 70), int)
    for x0, y0, w, h in tiles:
        cover[y0:y0 + h, x0:x0 + w] += 1
        assert w <= 32 and h <= 32
    assert (cover == 1).all()
    assert photo_tiles(70, 45, 70) == [(0, 0, 70, 45)] and photo_tiles(70, 45, None) == [(0, 0, 70, 45)]
    assert padded_window((32, 0, 32, 32), 3, 70, 45) == (29, 0, 38, 35)


def test_tiled_footprint_equals_whole(scene, passes):
    from solve.raycast import photo_tiles

    corner, inp, _ = scene
    _, whole, _, tiled = passes
    n_tex = corner.tex_w * corner.tex_h
    face = corner.face_of_texel.ravel()
    for a, b in zip(whole, tiled):
        assert a.tiles == 1 and b.tiles == 4
        assert b.hits is None and a.hits is not None  # a tiled photo keeps no rays
        # compact storage: int32 indices, float32 weights, one index for footprint and coverage
        assert b.footprint.pixel.dtype == np.int32 and b.footprint.weight.dtype == np.float32
        assert b.coverage.pixel is b.footprint.pixel
        # the pixels whose sub-rays all hit the mesh: the same except where jitter decides
        assert np.mean(a.pixel_full != b.pixel_full) < 0.02
        assert np.mean(a.pixel_seen != b.pixel_seen) < 0.02
        # per face: the same total weight and coverage (seams included: the halo); another
        # seed of the whole photo differs by up to 6 % on a face (jitter at the boundaries)
        for fpa, fpb in ((a.footprint, b.footprint), (a.coverage, b.coverage)):
            ta, tb = fpa.texel_weight(), fpb.texel_weight()
            assert abs(tb.sum() / ta.sum() - 1) < 0.01
            for f in range(len(corner.face_names)):
                sa, sb = ta[face == f].sum(), tb[face == f].sum()
                if sa > 20:  # seed to seed of the whole photo: up to 6.5 % (the 'top' sliver's coverage)
                    assert abs(sb / sa - 1) < 0.08, (corner.face_names[f], sa, sb)
        # the falloff weights at the seams (photo rows/columns next to a tile border)
        wa = np.bincount(a.footprint.pixel, weights=a.footprint.weight, minlength=W * H).reshape(H, W)
        wb = np.bincount(b.footprint.pixel, weights=b.footprint.weight, minlength=W * H).reshape(H, W)
        seam = np.zeros((H, W), bool)
        for x0, y0, _, _ in photo_tiles(W, H, TILE):
            if x0:
                seam[:, x0 - 3:x0 + 3] = True
            if y0:
                seam[y0 - 3:y0 + 3, :] = True
        assert abs(wb[seam].sum() / wa[seam].sum() - 1) < 0.04  # a doubled or lost halo: > 10 %
        assert ta.shape == (n_tex,)


def test_streamed_surface_pairs_equal_the_rays(scene, passes):
    from solve.iterate import _surface_pairs
    from solve.smooth import surface_neighbours

    corner, _, _ = scene
    _, whole, _, tiled = passes
    a0, b0 = surface_neighbours([pp.hits for pp in whole], corner.tex_w, corner.tex_h)
    a1, b1 = _surface_pairs(whole, corner.tex_w, corner.tex_h)
    assert len(a0) > 100 and np.array_equal(a0, a1) and np.array_equal(b0, b1)
    a2, b2 = _surface_pairs(tiled, corner.tex_w, corner.tex_h)
    both = len(np.intersect1d(a0 * 10**6 + b0, a2 * 10**6 + b2))
    assert both > 0.95 * len(a0)


def test_tiled_render_has_no_seams(scene):
    from solve.iterate import SolveSettings, _Renderer
    from solve.raycast import photo_tiles

    corner, inp, _ = scene
    alb = np.full((corner.tex_h, corner.tex_w, 3), 0.5, np.float32)
    Rw = _Renderer(inp, SolveSettings(spp=64, tile=None), alb).render(0, 64, 5, 1)
    Rt = _Renderer(inp, SolveSettings(spp=64, tile=TILE), alb).render(0, 64, 5, 1)
    assert Rt.shape == Rw.shape == (H, W, 3) and np.all(np.isfinite(Rt))
    # each tile's mean equals the whole render's mean over it (no offset, flip or seam)
    for x0, y0, w, h in photo_tiles(W, H, TILE):
        a = Rw[y0:y0 + h, x0:x0 + w].mean()
        b = Rt[y0:y0 + h, x0:x0 + w].mean()
        assert abs(b / a - 1) < 0.03
    # and pixel by pixel within the render noise: an image shifted by one pixel is not
    lum_w, lum_t = Rw.mean(axis=2), Rt.mean(axis=2)
    err = np.median(np.abs(lum_t - lum_w) / np.maximum(lum_w, 1e-6))
    shifted = np.median(np.abs(np.roll(lum_t, 1, axis=1) - lum_w) / np.maximum(lum_w, 1e-6))
    assert err < 0.1 and err < 0.6 * shifted


def test_tiled_solve_equals_whole(scene, passes):
    from solve.iterate import solve_albedo
    from solve.outputs import solve_summary

    corner, inp, _ = scene
    s_whole, whole, s_tiled, tiled = passes
    rw = solve_albedo(inp, s_whole, prepared=whole)
    rt = solve_albedo(inp, s_tiled, prepared=tiled)
    firm = (rw.confidence > 0.5) & (rt.confidence > 0.5)
    assert firm.sum() > 150
    d = (np.abs(rt.albedo - rw.albedo) / rw.albedo)[firm]
    # two solves of the same scene differ by render noise (spp 16, 4 iterations): ≈ 1.5 % median
    assert np.median(d) < 0.035 and np.percentile(d, 90) < 0.10
    e_w = np.median((np.abs(rw.albedo - corner.albedo) / corner.albedo)[firm])
    e_t = np.median((np.abs(rt.albedo - corner.albedo) / corner.albedo)[firm])
    assert e_t < 1.5 * e_w + 0.01
    m = rt.memory
    assert m["tiles"] == [4, 4, 4] and m["tile"] == TILE
    st = m["stages_peak_rss_bytes"]
    assert 0 < st["geometry"] <= st["scene_build"] <= st["iterations"] <= st["final"] == m["peak_rss_bytes"]
    assert m["footprint_bytes_per_pixel"] < 40 and m["kept_bytes_per_pixel"] < 120
    doc = json.loads(json.dumps(solve_summary(rt, inp)))
    assert doc["memory"]["peak_rss_bytes"] == m["peak_rss_bytes"]
    assert all(h["peak_rss_bytes"] > 0 for h in doc["iterations"])


def test_memory_estimate_is_bounded_by_the_tile():
    from types import SimpleNamespace

    from solve import memory

    big = SimpleNamespace(width=6000, height=4000)  # 24 MP
    inp = SimpleNamespace(texture_size=(1024, 1024), photos=[SimpleNamespace(camera=big)] * 3)
    tiled = memory.estimate_solve_memory(inp, rays_per_axis=2, spp=16, tile=1024)
    whole = memory.estimate_solve_memory(inp, rays_per_axis=2, spp=16, tile=None)
    assert tiled.terms["rays"] == memory.PER_RAY * (1024 + 2 * memory.TILE_HALO) ** 2 * 4
    assert whole.terms["rays"] == memory.PER_RAY * 24_000_000 * 4
    assert tiled.terms["pixels"] == whole.terms["pixels"] == memory.PER_PIXEL * 72_000_000
    assert tiled.total < 23 * 2**30 < whole.total
    small = SimpleNamespace(width=600, height=400)
    assert memory.tile_pixels(small.width, small.height, 1024) == 240_000


def test_bad_tile_is_a_usage_error(scene, capsys, tmp_path):
    import unlight_cli

    _, _, path = scene
    rc = unlight_cli.main(["solve", str(path), "-o", str(tmp_path / "o"), "--tile", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--tile" in err[0]
