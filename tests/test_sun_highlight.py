"""The sun's highlight on the black sphere without demosaicing (issue 15): the merged mosaic
recovered from a demosaiced HDR, the Gaussian-PSF spot fit on its photosites, and the
circumsolar refill of the sun's hole in the sky. Ground truth: synthetic spots and skies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibrate.color import camera_to_rec709
from calibrate.demosaic import demosaic_hue_Cok1987
from calibrate.mirror import fill_aureole, fill_split
from calibrate.sun import _centroid, fit_spot, photosites_from_attributes
from rigs.lighting import env_directions, env_solid_angles

CM = np.array([[8139, -2171, -663], [-8747, 16541, 2295], [-1925, 2008, 8093]], float) / 10000  # a D700
BGGR = np.array([[2, 1], [1, 0]])
ATTRS = {"cfaPattern": "BGGR", "colorMatrix": [float(v) for v in CM.reshape(-1)]}


def _mosaic_spot(centre, *, size=24, sigma=0.5, colour=(1.0, 0.8, 0.55), bg=(0.02, 0.03, 0.025),
                 peak=1.0, rng=None):
    """A camera-RGB Gaussian spot sampled at each photosite's own colour (a Bayer mosaic)."""
    yy, xx = np.mgrid[:size, :size]
    g = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma ** 2))
    cam = np.asarray(bg)[None, None, :] + peak * g[..., None] * np.asarray(colour)[None, None, :]
    ch = BGGR[yy % 2, xx % 2]
    m = np.take_along_axis(cam, ch[..., None], axis=-1)[..., 0]
    if rng is not None:
        m = m * (1 + 0.003 * rng.normal(size=m.shape))
    return m.astype(np.float32)


def _hdr_of(mosaic):
    """The HDR pipeline's image: demosaic, then camera RGB → Rec.709 (calibrate.hdr)."""
    cam = demosaic_hue_Cok1987(mosaic, BGGR)
    return (cam.astype(np.float64) @ camera_to_rec709(CM).T).astype(np.float32)


def test_photosites_recovered_exactly_from_the_hdr(rng):
    mosaic = _mosaic_spot((11.3, 12.6), rng=rng) + rng.uniform(0.01, 0.2, (24, 24)).astype(np.float32)
    rgb = _hdr_of(mosaic)
    ps, why = photosites_from_attributes(ATTRS)
    assert ps is not None, why
    yy, xx = np.mgrid[:24, :24]
    vals, ch = ps.values(rgb, xx, yy)
    assert np.array_equal(ch, BGGR[yy % 2, xx % 2])
    np.testing.assert_allclose(vals, mosaic, rtol=2e-5, atol=1e-7)


@pytest.mark.parametrize("attrs, reason", [({}, "no Bayer pattern"),
                                           ({**ATTRS, "undistorted": 1}, "undistorted"),
                                           ({**ATTRS, "colourCorrection": "chart"}, "colour-corrected")])
def test_no_photosites_without_a_plain_bayer_hdr(attrs, reason):
    ps, why = photosites_from_attributes(attrs)
    assert ps is None and reason in why


def test_spot_fit_on_photosites_is_not_moved_by_demosaicing(rng):
    """A 1-px spot (σ = 0.5 px, the probe render's PSF) at 30 sub-pixel positions: the old
    5×5 centroid of the demosaiced luminance is off by up to ~0.1 px (0.25° of sun on a
    40-px sphere); the PSF fit on the photosites by < 0.02 px."""
    ps, _ = photosites_from_attributes(ATTRS)
    err_fit, err_centroid, sig = [], [], []
    for _ in range(30):
        c = np.array([11.0, 12.0]) + rng.uniform(0, 2, 2)
        mosaic = _mosaic_spot(c, rng=rng)
        rgb = _hdr_of(mosaic)
        lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
        py, px = np.unravel_index(np.argmax(lum), lum.shape)
        c5, _ = _centroid(lum, (py, px))
        yy, xx = np.mgrid[py - 3:py + 4, px - 3:px + 4]
        vals, ch = ps.values(rgb, xx, yy)
        f = fit_spot(vals, xx, yy, ch, init=c5)
        assert f["success"]
        err_fit.append(np.linalg.norm(f["centre"] - c))
        err_centroid.append(np.linalg.norm(c5 - c))
        sig.append(f["sigma"])
    assert max(err_fit) < 0.02, max(err_fit)
    assert max(err_centroid) > 0.05, max(err_centroid)  # the effect the fit removes
    assert abs(np.median(sig) - 0.5) < 0.02


def test_spot_fit_on_one_channel_finds_a_wide_spot(rng):
    yy, xx = np.mgrid[:21, :21]
    v = 3.0 + 100 * np.exp(-((xx - 10.37) ** 2 + (yy - 9.81) ** 2) / (2 * 1.7 ** 2))
    f = fit_spot(v + 0.2 * rng.normal(size=v.shape), xx, yy, init=(10, 10))
    assert np.linalg.norm(f["centre"] - [10.37, 9.81]) < 0.01 and abs(f["sigma"] - 1.7) < 0.02


def _clear_sky(d, to_sun):
    """A Perez-shaped clear sky (Preetham's gradation and circumsolar terms, T ≈ 3)."""
    cos_t = np.clip(d[..., 1], 0.02, 1)
    gam = np.arccos(np.clip(d @ to_sun, -1, 1))
    f = (1 - 1.0 * np.exp(-0.32 / cos_t)) * (1 + 10 * np.exp(-2.6 * gam) + 0.45 * np.cos(gam) ** 2)
    sky = 4000 * f[..., None] * np.array([0.85, 1.0, 1.25])
    return np.where(d[..., 1:2] > 0, sky, 1500.0).astype(np.float32)


def _horizontal_irradiance(env):
    h, w = env.shape[:2]
    d = env_directions(w, h)
    wgt = np.broadcast_to(env_solid_angles(w, h), (h, w)) * np.maximum(d[..., 1], 0)
    return (env * wgt[..., None]).sum(axis=(0, 1))


@pytest.mark.parametrize("elevation", [25.0, 50.0])
def test_sun_hole_refilled_with_the_aureole(elevation):
    """A 20° hole around the sun in a sky with a strong aureole: the smooth fill leaves the
    horizontal sky irradiance ~5 % low (the issue's dark patch); the circumsolar profile
    within 1 % (0.1–0.7 % measured)."""
    e = math.radians(elevation)
    s = np.array([math.cos(e) * 0.6, math.sin(e), math.cos(e) * 0.8])
    d = env_directions(512, 256)
    truth = _clear_sky(d, s)
    hole = np.degrees(np.arccos(np.clip(d @ s, -1, 1))) < 20
    valid = ~hole
    smooth = fill_split(np.where(valid[..., None], truth, 0), valid)
    refilled, rep = fill_aureole(smooth, hole, valid, s)
    e_true = _horizontal_irradiance(truth)
    before = _horizontal_irradiance(smooth) / e_true - 1
    after = _horizontal_irradiance(refilled) / e_true - 1
    assert rep["applied"] and abs(rep["hole_deg"] - 20) < 1
    assert np.all(before < -0.03), before
    assert np.all(np.abs(after) < 0.01) and np.all(np.abs(after) < 0.2 * np.abs(before)), (before, after)
    assert np.array_equal(refilled[valid], smooth[valid])  # measured sky untouched


def test_sun_hole_left_alone_where_the_sky_does_not_brighten():
    d = env_directions(256, 128)
    env = np.where(d[..., 1:2] > 0, 6000 * (1 + 2 * d[..., 1:2]) / 3, 1000.0).astype(np.float32)
    s = np.array([0.6, 0.2, -0.77]) / np.linalg.norm([0.6, 0.2, -0.77])
    hole = np.degrees(np.arccos(np.clip(d @ s, -1, 1))) < 15
    out, rep = fill_aureole(env, hole, ~hole, s)
    assert not rep["applied"] and "does not brighten" in rep["reason"]
    assert out is env


def test_probe_sun_disk_is_centred_on_the_board(mitsuba_variant):
    """The truth's sun disk is 10 km away: from the world origin, but the board is ~21 m
    from it and would see it 0.1° off ``to_sun``; the probe render centres it on the board."""
    from rigs.model import load_rig, preset_path
    from sim.probe import default_probe_camera, probe_scene_dict
    from sim.sky import lighting
    from sim.world import PROBE_POSITION
    from solve.scene import SUN_DISK_DISTANCE_M

    rig = load_rig(preset_path("virtual"))
    L = lighting("sunny-morning", width=64, height=32)
    cam = default_probe_camera(96, 72, position=PROBE_POSITION)
    d, layout, _ = probe_scene_dict(L.env, L.sun, camera=cam, board=rig.probe, spp=1, sphere_spp=0)
    M = np.array(d["sun"]["to_world"].matrix, float)
    centre = M[:3, 3]
    seen = centre - layout.spheres[1].centre_world
    ang = math.degrees(math.acos(np.clip(seen @ np.array(L.sun.to_sun) / np.linalg.norm(seen), -1, 1)))
    assert ang < 0.002, ang
    np.testing.assert_allclose(np.linalg.norm(centre - layout.board_centre), SUN_DISK_DISTANCE_M, rtol=1e-6)
