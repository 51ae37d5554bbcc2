"""sim.world / sim.render / sim bracket: ground-truth renders, the cache, DNG frame sources."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pytest

from sim.world import VirtualWorld, WorldError


@pytest.fixture(scope="module")
def world(tmp_path_factory, mitsuba_variant):
    return VirtualWorld("test", cache_dir=tmp_path_factory.mktemp("simcache"))


def test_schedule_covers_views_and_lightings(world):
    assert world.n_shots == 9
    assert len({s.view for s in world.shots}) >= 3
    suns = {s.lighting: world.lighting_named(s.lighting).sun is not None for s in world.shots}
    assert sum(suns.values()) >= 2 and not all(suns.values())
    with pytest.raises(WorldError, match="shot 9 out of range"):
        world.camera("structure", 9)
    with pytest.raises(WorldError, match="unknown camera role 'side'"):
        world.radiance("side", 0)
    with pytest.raises(WorldError, match="unknown lighting 'noon'"):
        VirtualWorld("test", schedule=[(0, "noon")], cache_dir=world.cache.dir)


def test_structure_render_is_sane_sunlit_brighter_than_shadow(world):
    from sim.render import surface_hits

    img = world.radiance("structure", 0)
    cam = world.camera("structure", 0)
    assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.min() >= 0
    L = world.lighting(0)
    h = surface_hits(world.mesh_path, cam, L.sun.to_sun)
    lit, shade = h["sunlit"], h["hit"] & ~h["sunlit"]
    assert lit.sum() > 50 and shade.sum() > 50
    g = img[..., 1]
    assert np.median(g[lit]) > 1.8 * np.median(g[shade])
    # sunlit marble/soil: E ≈ sun·cos + sky, ρ ≤ 0.86 → L < 0.86·(E_sun + E_sky)/π
    e_max = L.sun.irradiance[1] + L.meta["sky_illuminance_lux"] * 2
    assert np.percentile(g[h["hit"]], 99) < 0.86 * e_max / np.pi
    assert 200 < np.median(g[lit]) < 40_000
    # the sky behind the temple is the env map seen along the camera's rays (orientation of
    # the env convention through Mitsuba), away from the temple's silhouette
    from scipy.ndimage import binary_dilation

    from rigs.lighting import sample_env

    sky = ~binary_dilation(h["hit"], iterations=2)
    sky[-2:] = sky[:2] = False
    assert sky.sum() > 100
    _, d = cam.rays()
    expect = sample_env(L.env, d.reshape(cam.height, cam.width, 3))
    ratio = img[sky] / expect[sky]
    assert np.allclose(np.median(ratio, axis=0), 1.0, atol=0.03)
    assert 500 < np.median(g[sky]) < 20_000


def test_render_cache_hits_on_second_call(world):
    a = world.radiance("structure", 1)
    n = dict(world.renders)
    hits = world.cache.hits
    b = world.radiance("structure", 1)
    assert world.renders == n and world.cache.hits == hits + 1
    assert np.array_equal(a, b)
    again = VirtualWorld("test", cache_dir=world.cache.dir)
    c = again.radiance("structure", 1)
    assert again.renders["structure"] == 0 and np.array_equal(a, c)


def test_frames_are_seeded_dngs_with_the_right_exposure(world, tmp_path):
    import rawpy

    world.set_shot(0)
    src = world.frame_source("structure")
    settings = {"exposure_s": Fraction(1, 250), "f_number": 8.0, "iso": 100}
    blob, ext = src(settings)
    assert ext == "dng"
    twin = VirtualWorld("test", cache_dir=world.cache.dir)
    assert twin.expose("structure", settings, shot=0, frame=0) == blob  # same seed, same bytes
    other = VirtualWorld("test", cache_dir=world.cache.dir, seed=5)
    assert other.expose("structure", settings, shot=0, frame=0) != blob
    assert src(settings)[0] != blob  # the next frame has fresh noise
    p = tmp_path / "f.dng"
    p.write_bytes(blob)
    with rawpy.imread(str(p)) as r:
        raw = r.raw_image_visible.astype(np.float64)
        black = np.array(r.black_level_per_channel, np.float64)
        white = r.white_level
        pattern = r.raw_pattern.copy()
    sensor = world.sensor("structure")
    exp = sensor.expected_raw(world.radiance("structure", 0), exposure_s=Fraction(1, 250),
                              f_number=8.0, iso=100)
    ok = (exp < 0.9 * white) & (exp > black.max() + 50)
    assert ok.mean() > 0.5
    rel = (raw[ok] - exp[ok]) / (exp[ok] - black.min())
    assert abs(rel.mean()) < 0.02  # unbiased within noise
    assert pattern.shape == (2, 2) and white == sensor.white_level


def test_nd_filter_scales_the_signal(world, tmp_path):
    import rawpy

    s = world.sensor("structure")
    black = float(np.mean(s.black_levels))
    settings = {"exposure_s": Fraction(1, 250), "f_number": 8.0, "iso": 100}

    def mean_signal(nd):
        world.set_nd("structure", nd)
        p = tmp_path / f"nd{nd}.dng"
        p.write_bytes(world.expose("structure", settings, shot=0, frame=0))
        with rawpy.imread(str(p)) as r:
            return r.raw_image_visible.astype(float).mean() - black

    try:
        assert mean_signal(0.25) / mean_signal(1.0) == pytest.approx(0.25, rel=0.05)
    finally:
        world.set_nd("structure", 1.0)
    with pytest.raises(WorldError, match="ND transmittance"):
        world.set_nd("probe", 0.0)


def test_probe_view_is_lit_by_the_same_sky_and_sun(world):
    from sim.probe import probe_layout

    img = world.radiance("probe", 0)
    cam = world.camera("probe", 0)
    assert img.shape == (cam.height, cam.width, 3) and np.isfinite(img).all() and img.min() >= 0
    L = world.lighting(0)
    x0, y0, x1, y1 = probe_layout(cam, world.rig.probe).sphere("diffuse").bbox
    grey = img[y0:y1, x0:x1, 1].max()
    # the grey sphere's point facing the sun: ρ (E_sun + E_sky,part) / π
    rho = world.rig.probe.sphere("diffuse").albedo[1]
    e_sun, e_sky = L.sun.irradiance[1], L.meta["sky_illuminance_lux"]
    assert 0.8 * rho * e_sun / np.pi < grey < 1.2 * rho * (e_sun + 2 * e_sky) / np.pi
    overcast = world.radiance("probe", 6)
    assert overcast[y0:y1, x0:x1, 1].max() < 0.5 * grey
    assert world.radiance("probe", 3) is not None and world.renders["probe"] <= 3


def test_bracket_cli_writes_dngs_radiance_and_manifest(world, tmp_path, capsys):
    import rawpy

    from calibrate.exr import read_exr
    from unlight_cli import main

    out = tmp_path / "br"
    assert main(["sim", "bracket", "--out", str(out), "--quality", "test", "--cache",
                 str(world.cache.dir), "--json"]) == 0
    man = json.loads(capsys.readouterr().out)
    assert man["camera"] == "structure" and man["lighting"] == "sunny-morning"
    assert [f["exposure_s"] for f in man["frames"]] == ["1/4000", "1/1000", "1/250", "1/60", "1/15"]
    rad, _ = read_exr(out / "radiance.exr")
    assert np.array_equal(rad, world.radiance("structure", 0))
    for f in man["frames"]:
        with rawpy.imread(str(out / f["file"])) as r:
            assert r.raw_image_visible.shape == rad.shape[:2]
    assert main(["sim", "bracket", "--out", str(out), "--shot", "42"]) == 2  # a usage error
    assert "--shot" in capsys.readouterr().err


def test_ground_truth_export(world, tmp_path):
    from calibrate.exr import read_exr
    from rigs.lighting import load_sun
    from sim.building import read_ply

    paths = world.write_ground_truth(tmp_path / "truth")
    mesh = read_ply(paths["mesh"])
    assert mesh.n_triangles == world.mesh.n_triangles and len(mesh.charts) == len(world.mesh.charts)
    albedo, _ = read_exr(paths["albedo"])
    assert np.array_equal(albedo, world.albedo)
    assert set(paths["lighting"]) == {"sunny-morning", "sunny-afternoon", "overcast"}
    assert paths["lighting"]["overcast"]["sun"] is None
    sun = load_sun(paths["lighting"]["sunny-morning"]["sun"])
    assert sun.to_sun == pytest.approx(world.lighting_named("sunny-morning").sun.to_sun)
