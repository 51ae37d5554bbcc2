"""A small solar ephemeris for the sun-direction cross-check (calibrate must not import sim).

Meeus (1998), *Astronomical Algorithms*, 2nd ed., ch. 25 (low-accuracy solar coordinates:
the apparent longitude with the nutation/aberration correction of Eq. 25.8, ≈ 0.01°) and
ch. 12 (mean sidereal time, Eq. 12.4); the horizon transform (ch. 13) and Bennett's
refraction (ch. 16, Eq. 16.4). Good to ~0.02° in 1950–2050 — ample for flagging a sun
direction that disagrees with the clock by more than a few tenths of a degree (it ignores
ΔT ≈ 69 s, worth ~0.3′ of hour angle, and topocentric parallax, 0.0024°).

World frame (docs/conventions.md): +Y up; north = −Z, east = +X (as sim/sun_position.py): azimuth A
from north toward east gives ``to_sun = (sin A cos e, sin e, −cos A cos e)``.

Public objects
--------------
- :func:`solar_direction` (when (aware datetime), latitude_deg, longitude_deg) → (3,) to_sun
- :func:`solar_azimuth_elevation` → (azimuth_deg, elevation_deg)
"""

from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np

from rigs.errors import UnlightError


class EphemerisError(UnlightError):
    """A time without a time zone, or a site out of range."""


def _julian_day(when: datetime) -> float:
    if when.tzinfo is None:
        raise EphemerisError(f"ephemeris: time {when.isoformat()} has no time zone (UTC offset)")
    u = when.astimezone(timezone.utc)
    y, m = u.year, u.month
    d = u.day + (u.hour + (u.minute + (u.second + u.microsecond / 1e6) / 60) / 60) / 24
    if m <= 2:
        y, m = y - 1, m + 12
    a = y // 100
    b = 2 - a + a // 4
    return math.floor(365.25 * (y + 4716)) + math.floor(30.6001 * (m + 1)) + d + b - 1524.5


def solar_azimuth_elevation(when: datetime, latitude_deg: float, longitude_deg: float, *,
                            refraction: bool = True) -> tuple[float, float]:
    """Apparent solar azimuth (from north, eastward) and elevation in degrees."""
    if not -90 <= latitude_deg <= 90 or not -180 <= longitude_deg <= 180:
        raise EphemerisError(f"ephemeris: site ({latitude_deg}, {longitude_deg}) out of range")
    jd = _julian_day(when)
    t = (jd - 2451545.0) / 36525.0
    l0 = 280.46646 + 36000.76983 * t + 0.0003032 * t * t
    m = math.radians(357.52911 + 35999.05029 * t - 0.0001537 * t * t)
    c = ((1.914602 - 0.004817 * t - 0.000014 * t * t) * math.sin(m)
         + (0.019993 - 0.000101 * t) * math.sin(2 * m) + 0.000289 * math.sin(3 * m))
    omega = math.radians(125.04 - 1934.136 * t)
    lam = math.radians(l0 + c - 0.00569 - 0.00478 * math.sin(omega))
    eps0 = 23 + (26 + (21.448 - t * (46.815 + t * (0.00059 - t * 0.001813))) / 60) / 60
    eps = math.radians(eps0 + 0.00256 * math.cos(omega))
    ra = math.atan2(math.cos(eps) * math.sin(lam), math.cos(lam))
    dec = math.asin(math.sin(eps) * math.sin(lam))
    gmst = (280.46061837 + 360.98564736629 * (jd - 2451545.0) + 0.000387933 * t * t
            - t ** 3 / 38710000.0)
    h = math.radians((gmst + longitude_deg) % 360) - ra
    phi = math.radians(latitude_deg)
    sin_e = math.sin(phi) * math.sin(dec) + math.cos(phi) * math.cos(dec) * math.cos(h)
    e = math.asin(max(-1.0, min(1.0, sin_e)))
    az = math.atan2(-math.sin(h), math.tan(dec) * math.cos(phi) - math.sin(phi) * math.cos(h))
    e_deg = math.degrees(e)
    if refraction and e_deg > -1.0:
        e_deg += (1.02 / math.tan(math.radians(e_deg + 10.3 / (e_deg + 5.11)))) / 60.0
    return math.degrees(az) % 360.0, e_deg


def solar_direction(when: datetime, latitude_deg: float, longitude_deg: float) -> np.ndarray:
    """World-frame unit vector toward the sun (see the module docstring)."""
    az, el = solar_azimuth_elevation(when, latitude_deg, longitude_deg)
    a, e = math.radians(az), math.radians(el)
    return np.array([math.sin(a) * math.cos(e), math.sin(e), -math.cos(a) * math.cos(e)])
