"""The solar ephemeris: the sun's position from date, time and site (~0.005° for 1950–2050).

The one ephemeris of unlight: the virtual world places its sun with it (``sim.sky``) and the
lighting recovery cross-checks the measured sun against it (``calibrate.lighting``).

The apparent geocentric position follows Meeus (1998), *Astronomical Algorithms*, 2nd ed.,
ch. 25 ("Solar coordinates", the higher-accuracy variant with the first nutation terms of
ch. 22) and ch. 12 (apparent sidereal time). Topocentric parallax, the horizon transform and
atmospheric refraction follow the NREL Solar Position Algorithm (Reda & Andreas 2004, NREL/
TP-560-34302, doi:10.2172/15003974, Eqs. 37–44). Against SPA's published worked example
(2003-10-17 12:30:30 MST, Golden CO) this gives the topocentric zenith and azimuth within
~0.005°, and NREL's ``spa.c`` output for 2004-10-17 at the same site within 0.001°
(tests/test_ephemeris.py), well inside the 0.1° the sim and the 1° cross-check need.

It replaced a second, lighter implementation (Meeus ch. 25 low accuracy, no ΔT, no
parallax, refraction at standard air only) that calibrate used to carry. Against the two SPA
figures above, the angle between computed and published sun directions was 0.0043° and
0.0067° for that one, 0.0043° and 0.0008° for this one; the two agreed to within 0.01° over
a day at Athens.

World frame (docs/conventions.md): +Y up, north = −Z, east = +X. Azimuth is measured from
north toward east, so ``to_sun = (sin A cos e, sin e, −cos A cos e)``.

Public objects
--------------
- :func:`sun_position` → :class:`SolarPosition` (zenith, azimuth, elevation, ``to_sun``)
- :func:`solar_direction` (the world-frame unit vector toward the sun, as an array)
- :func:`to_sun_vector` (azimuth, elevation → unit vector), :func:`azimuth_elevation`
- :func:`julian_day`, :class:`EphemerisError`
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from rigs.errors import CalibrateError

DEFAULT_DELTA_T_S = 69.2  # TT − UT1 around 2020–2026 (IERS); 64.5 s in 2003


class EphemerisError(CalibrateError):
    """A time without a time zone, or a bad site, for the solar position."""


@dataclass(frozen=True)
class SolarPosition:
    """Topocentric solar position (degrees) and the world-frame unit vector toward the sun."""

    zenith_deg: float
    azimuth_deg: float  # from north, eastward, [0, 360)
    right_ascension_deg: float
    declination_deg: float
    distance_au: float

    @property
    def elevation_deg(self) -> float:
        return 90.0 - self.zenith_deg

    @property
    def to_sun(self) -> tuple[float, float, float]:
        return to_sun_vector(self.azimuth_deg, self.elevation_deg)


def to_sun_vector(azimuth_deg: float, elevation_deg: float) -> tuple[float, float, float]:
    """Unit vector toward the sun in the world frame (+Y up, north −Z, east +X)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.sin(a) * math.cos(e), math.sin(e), -math.cos(a) * math.cos(e))


def azimuth_elevation(to_sun: np.ndarray | tuple[float, float, float]) -> tuple[float, float]:
    """Inverse of :func:`to_sun_vector`: (azimuth from north eastward, elevation), degrees."""
    v = np.asarray(to_sun, dtype=np.float64)
    v = v / np.linalg.norm(v)
    el = math.degrees(math.asin(max(-1.0, min(1.0, v[1]))))
    az = math.degrees(math.atan2(v[0], -v[2])) % 360.0
    return az, el


def julian_day(when: datetime) -> float:
    """Julian Day (UT) of an aware datetime.

    Raises
    ------
    EphemerisError
        ``when`` has no time zone: a camera clock's local time is not an instant.
    """
    if when.tzinfo is None or when.utcoffset() is None:
        raise EphemerisError(f"ephemeris: time {when.isoformat()} has no time zone (UTC offset)")
    utc = when.astimezone(timezone.utc)
    j2000 = datetime(2000, 1, 1, 12, tzinfo=timezone.utc)
    return 2451545.0 + (utc - j2000) / timedelta(days=1)


def _refraction_deg(e0_deg: float, pressure_hpa: float, temperature_c: float) -> float:
    # SPA Eq. 42 (Bennett's formula with pressure/temperature scaling)
    if e0_deg < -(0.26667 + 0.5667):
        return 0.0
    return (pressure_hpa / 1010.0) * (283.0 / (273.0 + temperature_c)) * 1.02 / (
        60.0 * math.tan(math.radians(e0_deg + 10.3 / (e0_deg + 5.11))))


def sun_position(when: datetime, latitude_deg: float, longitude_deg: float, *,
                 elevation_m: float = 0.0, pressure_hpa: float = 1013.25,
                 temperature_c: float = 15.0, delta_t_s: float = DEFAULT_DELTA_T_S,
                 refraction: bool = True) -> SolarPosition:
    """Topocentric apparent position of the sun.

    Parameters
    ----------
    when : datetime
        The instant: an aware datetime, in any zone.
    latitude_deg, longitude_deg : float
        Site, degrees (north and east positive).
    elevation_m : float
        Site height above sea level (parallax only).
    pressure_hpa, temperature_c : float
        Local air for refraction (SPA Eq. 42).
    delta_t_s : float
        TT − UT in seconds.
    refraction : bool
        Apply atmospheric refraction to the elevation.

    Returns
    -------
    SolarPosition

    Raises
    ------
    EphemerisError
        No time zone on ``when``, latitude outside [−90, 90], longitude outside [−180, 180],
        or non-finite inputs.

    References
    ----------
    Meeus, J. (1998). Astronomical Algorithms, 2nd ed., Willmann-Bell, ch. 12, 22, 25.
    Reda, I., Andreas, A. (2004). Solar position algorithm for solar radiation applications.
    Solar Energy 76(5), 577–589. doi:10.1016/j.solener.2003.12.003
    """
    for name, v in (("latitude_deg", latitude_deg), ("longitude_deg", longitude_deg),
                    ("elevation_m", elevation_m), ("pressure_hpa", pressure_hpa),
                    ("temperature_c", temperature_c), ("delta_t_s", delta_t_s)):
        if not math.isfinite(v):
            raise EphemerisError(f"ephemeris: {name} must be finite, got {v!r}")
    if not -90.0 <= latitude_deg <= 90.0:
        raise EphemerisError(f"ephemeris: latitude_deg must be in [-90, 90], got {latitude_deg}")
    if not -180.0 <= longitude_deg <= 180.0:
        raise EphemerisError(f"ephemeris: longitude_deg must be in [-180, 180], got {longitude_deg}")
    rad, deg = math.radians, math.degrees
    jd = julian_day(when)
    jde = jd + delta_t_s / 86400.0
    T = (jde - 2451545.0) / 36525.0  # Julian centuries (TT) from J2000.0

    # Meeus 25.2–25.4: mean longitude, mean anomaly, eccentricity, equation of centre
    L0 = (280.46646 + 36000.76983 * T + 0.0003032 * T * T) % 360.0
    M = (357.52911 + 35999.05029 * T - 0.0001537 * T * T) % 360.0
    e = 0.016708634 - 0.000042037 * T - 0.0000001267 * T * T
    Mr = rad(M)
    C = ((1.914602 - 0.004817 * T - 0.000014 * T * T) * math.sin(Mr)
         + (0.019993 - 0.000101 * T) * math.sin(2 * Mr) + 0.000289 * math.sin(3 * Mr))
    true_long = L0 + C
    nu = rad(M + C)
    R = 1.000001018 * (1 - e * e) / (1 + e * math.cos(nu))  # Meeus 25.5, AU

    # Meeus 22: nutation (first terms, ~0.5" in longitude, 0.1" in obliquity)
    omega = rad(125.04452 - 1934.136261 * T)
    Ls = rad(280.4665 + 36000.7698 * T)
    Lm = rad(218.3165 + 481267.8813 * T)
    dpsi = (-17.20 * math.sin(omega) - 1.32 * math.sin(2 * Ls) - 0.23 * math.sin(2 * Lm)
            + 0.21 * math.sin(2 * omega)) / 3600.0
    deps = (9.20 * math.cos(omega) + 0.57 * math.cos(2 * Ls) + 0.10 * math.cos(2 * Lm)
            - 0.09 * math.cos(2 * omega)) / 3600.0
    eps0 = 23.0 + 26.0 / 60 + 21.448 / 3600 - (46.8150 * T + 0.00059 * T * T - 0.001813 * T ** 3) / 3600
    eps = rad(eps0 + deps)
    # apparent longitude: + nutation, − aberration (20.4898"/R)
    lam = rad(true_long + dpsi - 20.4898 / 3600.0 / R)
    alpha = math.atan2(math.cos(eps) * math.sin(lam), math.cos(lam))
    delta = math.asin(math.sin(eps) * math.sin(lam))

    # Meeus 12.4: mean sidereal time at Greenwich (UT), + equation of the equinoxes
    Tu = (jd - 2451545.0) / 36525.0
    theta0 = (280.46061837 + 360.98564736629 * (jd - 2451545.0) + 0.000387933 * Tu * Tu
              - Tu ** 3 / 38710000.0)
    theta = theta0 + dpsi * math.cos(eps)
    H = rad((theta + longitude_deg - deg(alpha)) % 360.0)  # local hour angle

    # SPA Eqs. 37–41: topocentric parallax
    phi = rad(latitude_deg)
    xi = rad(8.794 / 3600.0 / R)
    u = math.atan(0.99664719 * math.tan(phi))
    x = math.cos(u) + elevation_m / 6378140.0 * math.cos(phi)
    y = 0.99664719 * math.sin(u) + elevation_m / 6378140.0 * math.sin(phi)
    dalpha = math.atan2(-x * math.sin(xi) * math.sin(H), math.cos(delta) - x * math.sin(xi) * math.cos(H))
    delta_t = math.atan2((math.sin(delta) - y * math.sin(xi)) * math.cos(dalpha),
                         math.cos(delta) - x * math.sin(xi) * math.cos(H))
    Ht = H - dalpha

    # horizon coordinates (SPA Eqs. 41–46)
    e0 = deg(math.asin(math.sin(phi) * math.sin(delta_t) + math.cos(phi) * math.cos(delta_t) * math.cos(Ht)))
    el = e0 + (_refraction_deg(e0, pressure_hpa, temperature_c) if refraction else 0.0)
    gamma = deg(math.atan2(math.sin(Ht), math.cos(Ht) * math.sin(phi) - math.tan(delta_t) * math.cos(phi)))
    azimuth = (gamma + 180.0) % 360.0  # SPA's Γ is measured from south, westward
    return SolarPosition(zenith_deg=90.0 - el, azimuth_deg=azimuth,
                         right_ascension_deg=deg(alpha + dalpha) % 360.0,
                         declination_deg=deg(delta_t), distance_au=R)


def solar_direction(when: datetime, latitude_deg: float, longitude_deg: float, *,
                    elevation_m: float = 0.0) -> np.ndarray:
    """World-frame unit vector (3,) float64 toward the apparent sun (standard air).

    :func:`sun_position` ``(...).to_sun`` as an array; see it for the parameters.
    """
    return np.asarray(sun_position(when, latitude_deg, longitude_deg,
                                   elevation_m=elevation_m).to_sun, dtype=np.float64)
