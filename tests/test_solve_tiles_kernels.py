"""One compiled kernel for many tiles (issue 19): a tile is rendered through a *tile camera*
(solve.raycast.tile_sensor_dict: the photo's camera with its principal point moved to the
tile) instead of a film crop window, whose offset Mitsuba bakes into the kernel as a literal.
The tile camera casts the crop window's rays, ray for ray; tiles of one size — of one photo
or of different photos — reuse one kernel (checked on Dr.Jit's kernel history: the same
kernel hashes for every tile, where crop windows compile one kernel per tile).

The corner scene of tests/test_solve_support.py, 64×48 photos, tile 32.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from test_solve_support import build_corner, corner_cameras, corner_lightings, write_scene

W, H, TILE = 64, 48, 32


@pytest.fixture(scope="module")
def scene(tmp_path_factory, mitsuba_variant):
    from solve.io import load_scene_json

    tmp = tmp_path_factory.mktemp("tilek")
    corner = build_corner(tmp)
    path = write_scene(tmp, corner, corner_cameras(W, H), corner_lightings()[:1], spp=16)
    return load_scene_json(path)


def _kernels(fn):
    """(result of fn(), {JIT kernel hash: launches} of what it ran)."""
    import drjit as dr

    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        out = fn()
        hashes = Counter(k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    return out, hashes


def _aov(sc, sd):
    from solve import scene as msc

    mi = msc._mi()
    sd["sampler"] = {"type": "independent", "sample_count": 1, "seed": 3}
    return np.array(mi.render(sc, sensor=mi.load_dict(sd), spp=1, seed=3))


def test_tile_camera_casts_the_crop_windows_rays(scene):
    from solve import raycast
    from solve import scene as msc

    ph = scene.photos[0]
    cam = ph.camera.scaled(2)
    sc = raycast.geometry_scene(scene.mesh_path, ph.camera, ph.lighting.sun, rays_per_axis=2, seed=3)
    whole = _aov(sc, msc.sensor_dict(cam, spp=1, seed=3))
    for win in ((58, 0, 70, 70), (0, 26, 64, 70), (17, 9, 40, 33)):
        x0, y0, w, h = win
        crop = msc.sensor_dict(cam, spp=1, seed=3)
        crop["film"].update(crop_offset_x=x0, crop_offset_y=y0, crop_width=w, crop_height=h)
        a = _aov(sc, crop)
        b = _aov(sc, raycast.tile_sensor_dict(cam, win, spp=1, seed=3))
        assert a.shape == b.shape == (h, w, whole.shape[2])
        hit = b[..., -1] > 0
        assert hit.mean() > 0.3
        # the same rays and jitter as the crop window: positions agree to float precision
        pos = slice(-4, -1)
        assert np.max(np.abs(a[..., pos] - b[..., pos])) < 1e-4
        # and they are the whole film's pixels there (its own jitter: within one sub-pixel's spread)
        part = whole[y0:y0 + h, x0:x0 + w]
        both = hit & (part[..., -1] > 0)
        assert np.median(np.abs(part[..., pos][both] - b[..., pos][both])) < 0.05


def test_tiles_of_one_size_share_one_kernel(scene):
    from solve import scene as msc
    from solve.iterate import SolveSettings, _Renderer
    from solve.raycast import photo_tiles, tile_sensor_dict

    inp = scene
    alb = np.full((inp.texture_size[1], inp.texture_size[0], 3), 0.5, np.float32)
    r = _Renderer(inp, SolveSettings(spp=4, tile=TILE), alb)
    assert len(photo_tiles(W, H, TILE)) == 4
    r.render(0, 4, 1, 1)  # compiles (or loads from the disk cache) the tile kernel
    _, one = _kernels(lambda: r.render(1, 4, 2, 1))  # another photo's four tiles
    # every kernel ran once per tile: the four tiles are one kernel (not four compiles)
    assert one and set(one.values()) == {4}
    _, again = _kernels(lambda: r.render(0, 4, 3, 1))
    assert again == one  # another photo, another seed: the same kernels
    # the old way, a film crop window per tile, has one kernel per tile position
    mi = msc._mi()
    cam = inp.photos[0].camera

    def crops():
        for x0, y0, w, h in photo_tiles(W, H, TILE):
            d = tile_sensor_dict(cam, None, spp=4, seed=0)
            d["film"].update(crop_offset_x=x0, crop_offset_y=y0, crop_width=w, crop_height=h)
            msc.render(r.scenes[0], sensor=mi.load_dict(d), spp=4, seed=1)

    _, per_tile = _kernels(crops)
    assert sum(1 for n in per_tile.values() if n == 1) == 4  # the render kernel: one per tile


def test_geometry_pass_tiles_share_one_kernel(scene):
    from solve.iterate import SolveSettings, prepare_photo

    inp = scene
    s = SolveSettings(tile=TILE)
    prepare_photo(inp, inp.photos[0], s)
    pp, hashes = _kernels(lambda: prepare_photo(inp, inp.photos[1], s))
    assert pp.tiles == 4
    # each kernel of the ray cast (AOVs, sun visibility, film) ran once per tile: one compile
    assert hashes and set(hashes.values()) == {4}


def test_render_window_holds_the_tile_inside_the_photo():
    from solve.raycast import bucketed_window, padded_window, photo_tiles, render_window

    tiles = photo_tiles(6000, 4000, 1024)
    assert len(tiles) == 24 and {(w, h) for _, _, w, h in tiles} == {(1000, 1000)}
    pads = [padded_window(t, 3, 6000, 4000) for t in tiles]
    size = (max(p[2] for p in pads), max(p[3] for p in pads))
    assert size == (1006, 1006)
    for p in pads:
        x0, y0, w, h = render_window(p, size, 6000, 4000)
        assert (w, h) == size and 0 <= x0 <= p[0] and p[0] + p[2] <= x0 + w <= 6000
        assert 0 <= y0 <= p[1] and p[1] + p[3] <= y0 + h <= 4000
    assert render_window((0, 0, 70, 45), (80, 80), 70, 45) == (0, 0, 70, 45)
    # the voxel solve's crops: assorted sizes fall into multiples of 64 (few kernels)
    assert bucketed_window((100, 50, 70, 130), 600, 400) == (100, 50, 128, 192)
    assert bucketed_window((550, 300, 40, 90), 600, 400) == (536, 272, 64, 128)
