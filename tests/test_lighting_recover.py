"""Lighting recovery against sim/probe.py renders with a known sky and sun (issue 7).

Three skies (sunny afternoon, hazy noon, overcast) rendered once per test session at
512×384 (4 spp, 100 extra spp on each sphere). Each is recovered with and without the
rig's pixel hints; the sunny one also with the sun emulated as clipped by the sensor
(values above the clip level replaced by it, the ``clipped`` mask given). Tolerances
(issue 7): sun direction 0.25°, sun irradiance 3 % per channel, sky radiance 3 % median on
the measured upper hemisphere more than 10° from the sun; a Mitsuba render of the diffuse
sphere under the recovered env + sun reproduces the observed one within 2 %.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calibrate.lighting import recover_lighting
from calibrate.sun import angle_deg
from rigs.lighting import env_directions, sample_env
from rigs.model import load_rig

SKIES = ("sunny-afternoon", "hazy", "overcast")
W, H, SPP, SPHERE_SPP = 512, 384, 4, 100
CLIP_LEVEL = 3.0e6  # above the black highlight (~1e6), below the mirror's sun (~1e7)


@pytest.fixture(scope="session")
def rig(repo_root_session):
    return load_rig(repo_root_session / "rigs" / "virtual.toml")


@pytest.fixture(scope="session")
def repo_root_session():
    from pathlib import Path

    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def probe_camera():
    from sim.probe import default_probe_camera

    return default_probe_camera(W, H)


_RENDERS: dict = {}


def render_sky(name, rig, camera):
    if name not in _RENDERS:
        from sim.probe import render_probe
        from sim.sky import lighting

        L = lighting(name, width=512, height=256)
        img = render_probe(L.env, L.sun, camera=camera, board=rig.probe, spp=SPP, sphere_spp=SPHERE_SPP, seed=3)
        _RENDERS[name] = (L, img)
    return _RENDERS[name]


def hinted_board(rig, camera):
    """The rig's board with pixel hints a few pixels off the truth."""
    from sim.probe import probe_layout

    lay = probe_layout(camera, rig.probe)
    offs = [(2.5, -1.5, 2.0), (-2.0, 2.0, -1.5), (1.5, 2.5, 1.0)]
    spheres = tuple(dataclasses.replace(s, center_px=(float(t.centre_px[0] + o[0]), float(t.centre_px[1] + o[1])),
                                        radius_px=float(t.radius_px + o[2]))
                    for s, t, o in zip(rig.probe.spheres, lay.spheres, offs))
    return dataclasses.replace(rig.probe, spheres=spheres)


def sky_error(res, L):
    d = env_directions(*res.env.shape[1::-1])
    truth = sample_env(L.env, d)
    m = ~res.env_filled & (d[..., 1] > 0.0)
    if L.sun is not None:
        m &= d @ np.asarray(L.sun.to_sun) < np.cos(np.radians(10.0))
    return np.median(np.abs(res.env[m] / truth[m] - 1), axis=0), m.sum() / (d[..., 1] > 0).sum()


_RESULTS: dict = {}


def recovered(name, hints, rig, camera, mitsuba_variant):
    key = (name, hints)
    if key not in _RESULTS:
        L, img = render_sky(name, rig, camera)
        board = hinted_board(rig, camera) if hints else rig.probe
        _RESULTS[key] = (L, img, recover_lighting(img, board=board, camera=camera, env_width=512))
    return _RESULTS[key]


@pytest.mark.parametrize("hints", [False, True], ids=["hough", "hints"])
@pytest.mark.parametrize("name", SKIES)
def test_recovery_accuracy(name, hints, rig, probe_camera, mitsuba_variant):
    L, img, res = recovered(name, hints, rig, probe_camera, mitsuba_variant)
    assert [f.kind for f in res.fits] == ["mirror", "black", "diffuse"]
    assert all(f.source == ("hint" if hints else "hough") for f in res.fits)
    med, coverage = sky_error(res, L)
    assert coverage > 0.85
    assert np.all(med < 0.03), med
    if L.sun is None:
        assert res.sun is None and res.report["overcast"]
        assert np.all(res.irradiance_fit.irradiance == 0)
        assert np.all(res.irradiance_fit.residual_rel < 0.05)
        return
    assert res.sun is not None
    assert angle_deg(res.sun.to_sun, L.sun.to_sun) < 0.25
    rel = np.asarray(res.sun.irradiance) / np.asarray(L.sun.irradiance) - 1
    assert np.all(np.abs(rel) < 0.03), rel
    assert res.sun_sky_ratio > 1.0


def test_clipped_sun(rig, probe_camera, mitsuba_variant):
    """The sensor clips the sun on the mirror: the clipped mask is used, the result holds."""
    L, img = render_sky("sunny-afternoon", rig, probe_camera)
    clipped = (img > CLIP_LEVEL).any(axis=2)
    assert 0 < clipped.sum() < 50
    res = recover_lighting(np.minimum(img, CLIP_LEVEL), board=rig.probe, camera=probe_camera,
                           env_width=512, clipped_mask=clipped)
    assert res.observations["mirror"].clipped
    assert not res.observations["black"].clipped
    assert angle_deg(res.sun.to_sun, L.sun.to_sun) < 0.25
    assert res.cross_check_deg["black_vs_mirror"] < 1.0
    rel = np.asarray(res.sun.irradiance) / np.asarray(L.sun.irradiance) - 1
    assert np.all(np.abs(rel) < 0.03), rel
    med, _ = sky_error(res, L)
    assert np.all(med < 0.03)


@pytest.mark.parametrize("name", ["sunny-afternoon", "overcast"])
def test_diffuse_sphere_rerendered(name, rig, probe_camera, mitsuba_variant):
    """Closure: Mitsuba renders the board under the *recovered* env + sun; the diffuse
    sphere matches the observed one within 2 % (mean over the fit's pixels, per channel)."""
    from sim.probe import probe_scene_dict
    from solve.scene import load_scene, render

    L, img, res = recovered(name, False, rig, probe_camera, mitsuba_variant)
    d, layout, crops = probe_scene_dict(res.env, res.sun, camera=probe_camera, board=rig.probe, spp=16,
                                        sphere_spp=144, seed=11)
    k = [i for i, s in enumerate(layout.spheres) if s.kind == "diffuse"][0]
    sensor, (x0, y0, x1, y1) = crops[k]
    crop = render(load_scene(d), sensor=sensor, spp=144, seed=5)
    px = res.irradiance_fit.pixels.astype(int)
    obs = img[px[:, 1], px[:, 0]].astype(np.float64)
    ren = crop[px[:, 1] - y0, px[:, 0] - x0].astype(np.float64)
    rel = ren.mean(axis=0) / obs.mean(axis=0) - 1
    assert np.all(np.abs(rel) < 0.02), rel
    # and pixel by pixel, up to render noise
    assert np.median(np.abs(ren / obs - 1)) < 0.05


def test_outputs_written(tmp_path, rig, probe_camera, mitsuba_variant):
    import json

    from calibrate.exr import read_exr
    from rigs.lighting import load_sun

    L, img = render_sky("sunny-afternoon", rig, probe_camera)
    recover_lighting(img, board=rig.probe, camera=probe_camera, env_width=256, out_dir=tmp_path)
    env, meta = read_exr(tmp_path / "env.exr")
    assert env.shape == (128, 256, 3) and "mask" in meta["channels"]
    sun = load_sun(tmp_path / "sun.json")
    assert angle_deg(sun.to_sun, L.sun.to_sun) < 0.25
    doc = json.loads((tmp_path / "lighting.json").read_text())
    assert len(doc["spheres"]) == 3 and doc["sun_sky_ratio"] > 1 and not doc["overcast"]
    for png in ("sky_preview.png", "diffuse_check.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_end_to_end(tmp_path, rig, probe_camera, mitsuba_variant, capsys):
    """``unlight calibrate lighting`` on an EXR with a ``clipped`` channel."""
    import json

    from calibrate.exr import write_exr
    from rigs.atomic import atomic_write_json
    from unlight_cli import main

    L, img = render_sky("sunny-afternoon", rig, probe_camera)
    clipped = (img > CLIP_LEVEL).any(axis=2)
    write_exr(tmp_path / "probe.exr", np.minimum(img, CLIP_LEVEL), channels={"clipped": clipped.astype(np.float32)})
    atomic_write_json(tmp_path / "cam.json", probe_camera.to_dict())
    out = tmp_path / "light"
    rc = main(["calibrate", "lighting", str(tmp_path / "probe.exr"), "--rig", "rigs/virtual.toml",
               "--camera", str(tmp_path / "cam.json"), "-o", str(out), "--width", "256", "--json",
               "--time", "2004-06-15T16:30:00+03:00"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["observations"]["mirror"]["clipped"] is True
    assert doc["cross_check_deg"]["estimate_vs_ephemeris"] < 0.25  # the preset's sun is the ephemeris'
    assert (out / "env.exr").is_file() and (out / "sun.json").is_file()


@pytest.mark.slow
def test_through_sensor_and_merge(tmp_path, rig, probe_camera, mitsuba_variant):
    """The real path: radiance → the virtual probe camera's DNG bracket (sensor model:
    Bayer, noise, 14-bit clipping, ND) → calibrate's HDR merge → recover_lighting.

    At 1024×768 (spheres ~106 px in radius): the sun's highlight on the black sphere is
    sub-pixel and the sim sensor has no optical low-pass filter, so demosaicing aliases its
    centroid by ~0.1 px per channel — at 512×384 that alone is ~0.3°."""
    from calibrate.exr import read_exr
    from calibrate.hdr import hdr_from_files
    from sim.probe import default_probe_camera, render_probe
    from sim.sky import lighting
    from sim.sensor import probe_sensor

    probe_camera = default_probe_camera(1024, 768)
    L = lighting("sunny-afternoon", width=512, height=256)
    img = render_probe(L.env, L.sun, camera=probe_camera, board=rig.probe, spp=4, sphere_spp=64, seed=9)
    plan = rig.plan("sunny")["probe"]
    sensor = probe_sensor(probe_camera.width, probe_camera.height)
    rng = np.random.default_rng(7)
    paths, overrides = [], []
    for i, t in enumerate(plan.exposures_s):
        p = tmp_path / f"f{i:02d}.dng"
        p.write_bytes(sensor.capture(img, exposure_s=t, f_number=plan.f_number, iso=plan.iso,
                                     nd_transmittance=plan.nd_transmittance(i), rng=rng))
        paths.append(p)
        overrides.append({"nd_transmittance": plan.nd_transmittance(i)})
    hdr_from_files(paths, tmp_path / "probe.exr", overrides=overrides)
    rgb, meta = read_exr(tmp_path / "probe.exr")
    clipped = meta["channels"].get("clipped")
    res = recover_lighting(rgb, board=rig.probe, camera=probe_camera, env_width=512,
                           clipped_mask=None if clipped is None else clipped > 0.5)
    assert angle_deg(res.sun.to_sun, L.sun.to_sun) < 0.25
    rel = np.asarray(res.sun.irradiance) / np.asarray(L.sun.irradiance) - 1
    assert np.all(np.abs(rel) < 0.03), rel  # measured: −1.7 / −1.8 / −2.4 %
    med, _ = sky_error(res, L)
    assert np.all(med < 0.03), med
