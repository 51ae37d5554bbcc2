"""sim.sky: sky illuminance, sun radiance, env conventions (the ephemeris: test_ephemeris.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibrate.ephemeris import to_sun_vector
from rigs.lighting import env_directions, env_solid_angles, load_sun
from sim.sky import (SkyError, air_mass, clear_sky, lighting, overcast_sky, paint_sun,
                     preset_names, sky_illuminance, sun_for)


@pytest.mark.parametrize("elevation", [55.0, 70.0])
def test_clear_sky_sun_to_sky_illuminance_ratio(elevation):
    d = to_sun_vector(160.0, elevation)
    env = clear_sky(d, turbidity=2.5, width=256, height=128)
    sun = sun_for(d, turbidity=2.5)
    e_sky = sky_illuminance(env)[1]
    e_sun = sun.irradiance[1] * math.sin(math.radians(elevation))
    assert 4.0 < e_sun / e_sky < 10.0
    assert 8_000 < e_sky < 25_000  # lux: measured clear skies at high sun
    assert 70_000 < sun.irradiance[1] < 110_000  # direct normal illuminance
    zenith = env[0].mean(axis=0)[1]
    assert 1_000 < zenith < 8_000  # "a few thousand" cd/m²
    assert sun.radiance[1] > 1e5 * zenith and sun.radiance[1] > 5e8


def test_clear_sky_shape_and_colour():
    d = to_sun_vector(90.0, 30.0)
    env = clear_sky(d, turbidity=3.0, width=256, height=128)
    assert env.dtype == np.float32 and env.shape == (128, 256, 3)
    up = env_directions(256, 128)
    sky = up[..., 1] > 0.02
    # brightest sky pixel is circumsolar; the zenith is blue; the horizon brighter than the zenith
    i = np.argmax(np.where(sky, env[..., 1], 0))
    assert up.reshape(-1, 3)[i] @ np.asarray(d) > math.cos(math.radians(12))
    z = env[0].mean(axis=0)
    assert z[2] > z[0]
    opposite = env[62, 256 * 3 // 4]  # near the horizon, azimuth 270° (away from the sun)
    assert opposite[1] > env[0, 0, 1]
    assert np.isfinite(env).all() and env.min() >= 0
    # ground below the horizon: albedo × horizontal illuminance / π
    e_h = sky_illuminance(env) + np.asarray(sun_for(d, turbidity=3.0).irradiance) * d[1]
    assert np.allclose(env[-1, 0], np.array([0.22, 0.19, 0.15]) * e_h / np.pi, rtol=1e-4)


def test_sun_reddens_toward_the_horizon_and_hazes_dim_it():
    high = sun_for(to_sun_vector(180, 60), turbidity=2.5).irradiance
    low = sun_for(to_sun_vector(180, 5), turbidity=2.5).irradiance
    hazy = sun_for(to_sun_vector(180, 60), turbidity=7).irradiance
    assert low[0] / low[2] > 2 * high[0] / high[2]
    assert hazy[1] < 0.85 * high[1]
    assert air_mass(90.0) == pytest.approx(1.0, abs=1e-3) and 30 < air_mass(0.0) < 45
    with pytest.raises(SkyError, match="below the horizon"):
        sun_for(to_sun_vector(0, -5))
    with pytest.raises(SkyError, match="turbidity"):
        clear_sky((0, 1, 0), turbidity=40)


def test_overcast_has_no_sun_and_cie_illuminance():
    L = lighting("overcast", width=512, height=256)
    assert L.sun is None
    assert sky_illuminance(L.env)[1] == pytest.approx(7 * math.pi / 9 * 6000.0, rel=0.01)
    env = overcast_sky(width=256, height=128, zenith=3000.0)
    assert env[0, 0, 1] == pytest.approx(3000.0, rel=1e-3)
    cos_t = math.cos(63 / 127 * math.pi)  # row 63 of 128 is just above the horizon
    assert env[63, 0, 1] == pytest.approx(3000.0 * (1 + 2 * cos_t) / 3, rel=1e-3)  # → L_z/3


def test_paint_sun_conserves_irradiance():
    for el in (40.0, 85.0, 3.0):
        d = to_sun_vector(200.0, el)
        sun = sun_for(d, turbidity=3.0)
        env = clear_sky(d, width=512, height=256)
        painted = paint_sun(env, sun)
        om = env_solid_angles(512, 256)[..., None]
        added = ((painted.astype(np.float64) - env) * om).sum(axis=(0, 1))
        assert np.allclose(added, sun.irradiance, rtol=1e-4)
        col, row = np.unravel_index(np.argmax(painted[..., 1]), painted.shape[:2])[::-1]
        assert env_directions(512, 256)[row, col] @ np.asarray(d) > math.cos(math.radians(0.6))


def test_presets_and_save(tmp_path):
    assert {"sunny-morning", "sunny-afternoon", "hazy", "overcast", "sunset"} <= set(preset_names())
    m = lighting("sunny-morning", width=128, height=64)
    a = lighting("sunny-afternoon", width=128, height=64)
    s = lighting("sunset", width=128, height=64)
    assert m.sun.to_sun[0] > 0.5 and a.sun.to_sun[0] < -0.5  # east in the morning, west later
    assert 2 < s.sun.elevation_deg < 12 and s.sun.irradiance[0] > 2 * s.sun.irradiance[2]
    paths = m.save(tmp_path / "m")
    sun = load_sun(paths["sun"])
    assert sun.to_sun == pytest.approx(m.sun.to_sun)
    from calibrate.exr import read_exr

    env, _ = read_exr(paths["env"])
    assert np.array_equal(env, m.env)
    assert lighting("overcast", width=128, height=64).save(tmp_path / "o")["sun"] is None
    with pytest.raises(SkyError, match="unknown lighting preset 'noon'"):
        lighting("noon")
