"""calibrate.ephemeris, the one solar ephemeris: published SPA figures, the world frame, time zones."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from calibrate.ephemeris import (EphemerisError, azimuth_elevation, julian_day, solar_direction,
                                 sun_position, to_sun_vector)

GOLDEN = {"latitude_deg": 39.742476, "longitude_deg": -105.1786, "elevation_m": 1830.14,
          "pressure_hpa": 820, "temperature_c": 11, "delta_t_s": 67}


def test_sun_position_matches_spa_published_example():
    # Reda & Andreas 2004 (NREL SPA), Table A5.1: 2003-10-17 12:30:30 local (UTC-7),
    # Golden CO, 39.742476 N, 105.1786 W, 1830.14 m, 820 mbar, 11 °C, ΔT = 67 s →
    # topocentric zenith 50.11162°, azimuth 194.34024° (from north, eastward)
    p = sun_position(datetime(2003, 10, 17, 12, 30, 30, tzinfo=timezone(timedelta(hours=-7))),
                     39.742476, -105.1786, elevation_m=1830.14, pressure_hpa=820,
                     temperature_c=11, delta_t_s=67)
    assert p.zenith_deg == pytest.approx(50.11162, abs=0.01)
    assert p.azimuth_deg == pytest.approx(194.34024, abs=0.01)
    assert p.declination_deg == pytest.approx(-9.316179, abs=0.01)


def test_sun_at_athens_solstice_noon_and_frame():
    # solar noon at the Acropolis (23.7267 E) on 2004-06-21 is ≈ 10:27 UTC: the sun is due
    # south at 90 − 37.97 + 23.44 ≈ 75.5° (plus ~0.005° of refraction)
    best = max((sun_position(datetime(2004, 6, 21, 10, m, tzinfo=timezone.utc), 37.9715, 23.7267)
                for m in range(15, 40)), key=lambda p: p.elevation_deg)
    assert best.elevation_deg == pytest.approx(90 - 37.9715 + 23.44, abs=0.05)
    assert best.azimuth_deg == pytest.approx(180.0, abs=1.5)
    x, y, z = best.to_sun
    assert z > 0.2 and abs(x) < 0.05 and y > 0.9  # south = +Z in the world frame
    az, el = azimuth_elevation(to_sun_vector(90.0, 10.0))
    assert az == pytest.approx(90.0) and el == pytest.approx(10.0)
    assert to_sun_vector(90.0, 0.0) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)  # east = +X



def test_sun_position_matches_nrel_spa_c_2004():
    # NREL spa.c (Reda & Andreas's reference code, ±0.0003°) for 2004-10-17 12:30:30 UTC-7
    # at the SPA example site: zenith 50.391411°, azimuth 194.311962° (as pvlib's tests
    # of the C code list them); this ephemeris computed 0.0008° away
    when = datetime(2004, 10, 17, 12, 30, 30, tzinfo=timezone(timedelta(hours=-7)))
    p = sun_position(when, GOLDEN["latitude_deg"], GOLDEN["longitude_deg"],
                     **{k: v for k, v in GOLDEN.items() if k not in ("latitude_deg", "longitude_deg")})
    ref = to_sun_vector(194.3119618, 90 - 50.3914112)
    angle = np.degrees(np.arccos(np.clip(np.dot(p.to_sun, ref), -1, 1)))
    assert angle < 0.005
    assert p.zenith_deg == pytest.approx(50.3914112, abs=0.005)


def test_julian_day_and_solar_direction():
    # Meeus (1998) Example 7.a: 1957 October 4.81 UT = JD 2436116.31
    assert julian_day(datetime(1957, 10, 4, 19, 26, 24, tzinfo=timezone.utc)) == pytest.approx(2436116.31, abs=1e-6)
    when = datetime(2004, 6, 15, 9, 30, tzinfo=timezone(timedelta(hours=3)))
    d = solar_direction(when, 37.9715, 23.7267, elevation_m=150)
    assert d.shape == (3,) and d.dtype == np.float64
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(d, sun_position(when, 37.9715, 23.7267, elevation_m=150).to_sun)


def test_ephemeris_refuses_naive_times_and_bad_sites():
    with pytest.raises(EphemerisError, match="no time zone"):
        sun_position(datetime(2004, 6, 15, 12), 37.97, 23.73)
    when = datetime(2004, 6, 15, 12, tzinfo=timezone.utc)
    with pytest.raises(EphemerisError, match="latitude_deg must be in"):
        sun_position(when, 91.0, 0.0)
    with pytest.raises(EphemerisError, match="longitude_deg must be in"):
        solar_direction(when, 0.0, 200.0)
    with pytest.raises(EphemerisError, match="elevation_m must be finite"):
        sun_position(when, 0.0, 0.0, elevation_m=float("nan"))
