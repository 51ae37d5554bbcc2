"""Analytic skies and the sun for the virtual world, in the env-map convention of docs/conventions.md.

Units: the HDR units of the rig, which sim makes photometric — a pixel value of the G
channel is ≈ luminance in cd/m² (Y of linear Rec.709, D65), the sun's ``irradiance`` is ≈
illuminance on a surface facing the sun in lux. A clear zenith is a few thousand, the sun
disk ~1.5e9 at high elevation, matching the brackets of ``rigs/virtual.toml`` (the sensor
clips at V = N² / (t · ISO/100 · T_nd)).

Env maps are ``(H, W, 3) float32`` linear Rec.709, equirectangular 2:1 in Mitsuba's
``envmap`` convention (:mod:`rigs.lighting`), **sun removed** unless :func:`paint_sun` puts
it in. Below the horizon every map shows a uniform Lambertian ground of albedo
``ground_albedo`` lit by the sky and the sun: L = ρ_g · E_h / π.

Public objects (stable names; sim/probe.py, solve and the demo call them)
--------------------------------------------------------------------------
- ``clear_sky(to_sun, *, turbidity=3.0, width=1024, height=512, ground_albedo=GROUND_ALBEDO)
  -> (H, W, 3) float32``: Preetham et al. 1999 clear sky (horizon brightening, sky colour),
  turbidity 2 (very clear) … 10 (hazy).
- ``overcast_sky(*, width=1024, height=512, zenith=6000.0, ground_albedo=GROUND_ALBEDO)
  -> (H, W, 3) float32``: CIE standard overcast (Moon & Spencer 1942), L = Lz (1 + 2 cos θ)/3.
- ``sun_for(to_sun, *, turbidity=3.0, day_of_year=None) -> rigs.lighting.Sun``: the 0.53° sun
  seen through ``turbidity`` at the air mass of its elevation (Rayleigh, Ångström aerosol,
  ozone; spectral, integrated with the CIE 1931 observer). Raises :class:`SkyError` below the
  horizon.
- ``paint_sun(env, sun, *, supersample=8) -> env``: a copy with the sun disk added, energy
  conserving (Σ L·Ω over the disk pixels = the sun's irradiance, per channel).
- ``sky_illuminance(env) -> (3,)``: horizontal irradiance of the upper hemisphere of a map.
- ``lighting(name, *, width=1024, height=512) -> Lighting(name, env, sun, meta)``: named
  presets — see :data:`PRESETS` (``sunny-morning``, ``sunny-afternoon``, ``hazy``,
  ``overcast``, ``sunset``); ``Lighting.save(dir)`` writes ``env.exr`` + ``sun.json``.
- ``clear_lighting(to_sun, turbidity=…, ...) -> Lighting``, ``preset_names()``.

References
----------
Preetham, A. J., Shirley, P., Smits, B. (1999). A practical analytic model for daylight.
SIGGRAPH 99, 91–100. doi:10.1145/311535.311545 (Perez function Eq. 3, Appendix A.2
coefficients, zenith luminance and chromaticity, Appendix A.1 sun attenuation).
Perez, R., Seals, R., Michalsky, J. (1993). All-weather model for sky luminance distribution.
Solar Energy 50(3), 235–245. doi:10.1016/0038-092X(93)90017-I
Moon, P., Spencer, D. E. (1942). Illumination from a non-uniform sky. Illum. Eng. 37, 707–726
(the CIE standard overcast sky, CIE S 011/E:2003 type 1).
Kasten, F., Young, A. T. (1989). Revised optical air mass tables and approximation formula.
Applied Optics 28(22), 4735–4738. doi:10.1364/AO.28.004735
Darula, S., Kittler, R., Gueymard, C. A. (2005). Reference luminous solar constant and solar
luminance for illuminance calculations. Solar Energy 79(5), 559–565 (133.8 klx).
Wyman, C., Sloan, P.-P., Shirley, P. (2013). Simple analytic approximations to the CIE XYZ
colour matching functions. JCGT 2(2), 1–11 (the multi-lobe fit, Eq. 2).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np

from rigs.errors import SimError
from rigs.jsonio import to_jsonable
from rigs.lighting import (SUN_ANGULAR_DIAMETER_DEG, Sun, direction_to_pixel, env_directions,
                           env_solid_angles, pixel_to_direction, save_sun)

GROUND_ALBEDO = (0.22, 0.19, 0.15)  # dry Attic soil / limestone dust
SOLAR_ILLUMINANCE_LUX = 133_800.0  # luminous solar constant, Darula et al. 2005
SUN_TEMPERATURE_K = 5778.0  # extraterrestrial spectrum shape (blackbody)

# XYZ → linear Rec.709 (D65): the D65 white (0.9505, 1, 1.089) maps to (1, 1, 1)
XYZ_TO_REC709 = np.array([[3.2404542, -1.5371385, -0.4985314],
                          [-0.9692660, 1.8760108, 0.0415560],
                          [0.0556434, -0.2040259, 1.0572252]])
D65_XY = (0.31271, 0.32902)

ATHENS = {"latitude_deg": 37.9715, "longitude_deg": 23.7267, "elevation_m": 150.0,
          "utc_offset_h": 3.0}


class SkyError(SimError):
    """Bad sky parameters (turbidity, size, a sun below the horizon, an unknown preset)."""


# --------------------------------------------------------------------------- colour helpers

def xyY_to_rec709(x, y, Y) -> np.ndarray:
    """Chromaticity (x, y) and luminance Y (arrays) → (..., 3) linear Rec.709."""
    x, y, Y = (np.asarray(a, dtype=np.float64) for a in (x, y, Y))
    y = np.maximum(y, 1e-6)
    X = x / y * Y
    Z = (1.0 - x - y) / y * Y
    xyz = np.stack([X, Y, Z], axis=-1)
    return xyz @ XYZ_TO_REC709.T


def _cmf_wyman2013(lam_nm: np.ndarray) -> np.ndarray:
    """CIE 1931 2° colour matching functions, Wyman et al. 2013 multi-lobe fit: (N, 3)."""
    def g(mu, s1, s2):
        s = np.where(lam_nm < mu, s1, s2)
        return np.exp(-0.5 * ((lam_nm - mu) / s) ** 2)

    xb = 1.056 * g(599.8, 37.9, 31.0) + 0.362 * g(442.0, 16.0, 26.7) - 0.065 * g(501.1, 20.4, 26.2)
    yb = 0.821 * g(568.8, 46.9, 40.5) + 0.286 * g(530.9, 16.3, 31.1)
    zb = 1.217 * g(437.0, 11.8, 36.0) + 0.681 * g(459.0, 26.0, 13.8)
    return np.stack([xb, yb, zb], axis=-1)


_LAM_NM = np.arange(380.0, 781.0, 5.0)


def _planck(lam_nm: np.ndarray, temperature_k: float) -> np.ndarray:
    lam_m = lam_nm * 1e-9
    return lam_m ** -5 / np.expm1(1.4387769e-2 / (lam_m * temperature_k))


# --------------------------------------------------------------------------- sun

def air_mass(elevation_deg: float) -> float:
    """Relative optical air mass, Kasten & Young (1989), Eq. 3 (zenith angle in degrees)."""
    z = 90.0 - elevation_deg
    if z >= 91.0:
        return math.inf
    return 1.0 / (math.cos(math.radians(z)) + 0.50572 * (96.07995 - z) ** -1.6364)


def sun_transmittance(elevation_deg: float, turbidity: float, lam_nm: np.ndarray = _LAM_NM) -> np.ndarray:
    """Spectral direct-beam transmittance of the atmosphere (Preetham 1999, Appendix A.1).

    Rayleigh τ_R = exp(−0.008735 λ^−4.08 m) (λ in µm), aerosol (Ångström) τ_a =
    exp(−β λ^−α m) with α = 1.3, β = 0.04608 T − 0.04586, and Chappuis-band ozone
    (0.35 atm-cm; a Gaussian fit of the band, peak 0.14 /cm at 602 nm).
    """
    m = air_mass(elevation_deg)
    if not math.isfinite(m):
        return np.zeros_like(lam_nm)
    lam_um = lam_nm / 1000.0
    beta = max(0.04608 * turbidity - 0.04586, 0.0)
    tau_r = 0.008735 * lam_um ** -4.08
    tau_a = beta * lam_um ** -1.3
    tau_o = 0.35 * 0.14 * np.exp(-0.5 * ((lam_nm - 602.0) / 55.0) ** 2)
    return np.exp(-(tau_r + tau_a + tau_o) * m)


def _check_turbidity(turbidity: float) -> float:
    t = float(turbidity)
    if not math.isfinite(t) or not 1.7 <= t <= 12.0:
        raise SkyError(f"sky: turbidity must be in [1.7, 12] (Preetham's valid range), got {turbidity}")
    return t


def _unit(to_sun, what: str = "to_sun") -> np.ndarray:
    v = np.asarray(to_sun, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise SkyError(f"sky: {what} must be a finite non-zero 3-vector, got {to_sun!r}")
    return v / np.linalg.norm(v)


def sun_for(to_sun, *, turbidity: float = 3.0, day_of_year: int | None = None,
            angular_diameter_deg: float = SUN_ANGULAR_DIAMETER_DEG) -> Sun:
    """The sun seen from the ground: direction, irradiance (≈ lux, linear Rec.709), 0.53°.

    Parameters
    ----------
    to_sun : (3,) array-like
        Direction toward the sun, world frame (+Y up); elevation must be > −0.5°.
    turbidity : float
        Linke-like turbidity of Preetham 1999 (2 very clear, 3 clear, 6–8 hazy).
    day_of_year : int, optional
        Scales the extraterrestrial illuminance by the Earth–Sun distance (±3.3 %).

    Returns
    -------
    rigs.lighting.Sun
        ``irradiance`` = E_v0 · (spectral transmittance integrated against the sun's spectrum
        and the CIE observer), coloured by the airmass: white-yellow high, orange-red low.

    Raises
    ------
    SkyError
        Sun below the horizon, or turbidity out of range.
    """
    d = _unit(to_sun)
    t = _check_turbidity(turbidity)
    el = math.degrees(math.asin(d[1]))
    if el <= -0.5:
        raise SkyError(f"sky: the sun is below the horizon (elevation {el:.2f}°); use an overcast or night sky")
    cmf = _cmf_wyman2013(_LAM_NM)
    s0 = _planck(_LAM_NM, SUN_TEMPERATURE_K)
    y0 = float(s0 @ cmf[:, 1])
    e0 = SOLAR_ILLUMINANCE_LUX
    if day_of_year is not None:
        e0 *= 1.0 + 0.033 * math.cos(2 * math.pi * (int(day_of_year) - 3) / 365.0)
    xyz = (s0 * sun_transmittance(el, t)) @ cmf / y0 * e0
    rgb = np.maximum(XYZ_TO_REC709 @ xyz, 0.0)
    return Sun(tuple(d), tuple(float(v) for v in rgb), angular_diameter_deg)


# --------------------------------------------------------------------------- Preetham sky

def _perez(theta, gamma, coeffs):
    A, B, C, D, E = coeffs
    cos_t = np.maximum(np.cos(theta), 1e-3)  # the horizon: exp(B/cos θ) → 0 for B < 0
    return (1.0 + A * np.exp(B / cos_t)) * (1.0 + C * np.exp(D * gamma) + E * np.cos(gamma) ** 2)


def _preetham_coefficients(t: float):
    # Preetham 1999, Appendix A.2 (distribution coefficients as functions of turbidity)
    cY = (0.1787 * t - 1.4630, -0.3554 * t + 0.4275, -0.0227 * t + 5.3251, 0.1206 * t - 2.5771,
          -0.0670 * t + 0.3703)
    cx = (-0.0193 * t - 0.2592, -0.0665 * t + 0.0008, -0.0004 * t + 0.2125, -0.0641 * t - 0.8989,
          -0.0033 * t + 0.0452)
    cy = (-0.0167 * t - 0.2608, -0.0950 * t + 0.0092, -0.0079 * t + 0.2102, -0.0441 * t - 1.6537,
          -0.0109 * t + 0.0529)
    return cY, cx, cy


def _preetham_zenith(t: float, theta_s: float) -> tuple[float, float, float]:
    """Zenith luminance (cd/m²) and chromaticity (Preetham 1999, Appendix A.2)."""
    chi = (4.0 / 9.0 - t / 120.0) * (math.pi - 2.0 * theta_s)
    Yz = ((4.0453 * t - 4.9710) * math.tan(chi) - 0.2155 * t + 2.4192) * 1000.0
    tt = np.array([t * t, t, 1.0])
    th = np.array([theta_s ** 3, theta_s ** 2, theta_s, 1.0])
    Mx = np.array([[0.00166, -0.00375, 0.00209, 0.0],
                   [-0.02903, 0.06377, -0.03202, 0.00394],
                   [0.11693, -0.21196, 0.06052, 0.25886]])
    My = np.array([[0.00275, -0.00610, 0.00317, 0.0],
                   [-0.04214, 0.08970, -0.04153, 0.00516],
                   [0.15346, -0.26756, 0.06670, 0.26688]])
    return max(Yz, 0.0), float(tt @ Mx @ th), float(tt @ My @ th)


def _check_size(width: int, height: int) -> None:
    if isinstance(width, bool) or isinstance(height, bool) or int(width) != width \
            or int(height) != height or width < 8 or height < 4 or width != 2 * height:
        raise SkyError(f"sky: env map must be 2:1 with height >= 4, got {width}x{height}")


def _add_ground(env: np.ndarray, dirs: np.ndarray, e_h: np.ndarray, ground_albedo) -> np.ndarray:
    rho = np.asarray(ground_albedo, dtype=np.float64).reshape(3)
    if np.any(rho < 0) or np.any(rho > 1):
        raise SkyError(f"sky: ground_albedo must be in [0, 1], got {ground_albedo!r}")
    below = dirs[..., 1] < 0
    env[below] = rho * np.asarray(e_h) / math.pi
    return env


def sky_illuminance(env: np.ndarray) -> np.ndarray:
    """Horizontal irradiance (≈ lux per channel) from the upper hemisphere of an env map."""
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    d = env_directions(w, h)
    cos_t = np.clip(d[..., 1], 0.0, None)[..., None]
    return (env * cos_t * env_solid_angles(w, h)[..., None]).sum(axis=(0, 1))


def _preetham_illuminance(elevation_deg: float, turbidity: float, n: int = 64) -> float:
    """Horizontal illuminance of Preetham's (uncalibrated) sky, by quadrature."""
    d_sun = np.array([math.cos(math.radians(elevation_deg)), math.sin(math.radians(elevation_deg)), 0.0])
    theta = (np.arange(n) + 0.5) / n * (math.pi / 2)
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * (2 * math.pi)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], axis=-1)
    gamma = np.arccos(np.clip(dirs @ d_sun, -1.0, 1.0))
    cY, _, _ = _preetham_coefficients(turbidity)
    Yz, _, _ = _preetham_zenith(turbidity, math.pi / 2 - math.radians(elevation_deg))
    Y = np.maximum(Yz * _perez(th, gamma, cY) / _perez(0.0, math.pi / 2 - math.radians(elevation_deg), cY), 0)
    dw = (math.pi / 2 / n) * (2 * math.pi / (2 * n)) * np.sin(th)
    return float((Y * np.cos(th) * dw).sum())


CALIBRATION_TURBIDITY = 2.5


def sky_calibration(elevation_deg: float) -> float:
    """Scale from Preetham's absolute sky luminance to a measured clear-sky level.

    Preetham's zenith-luminance fit overestimates measured clear skies (Zotti, Wilkie,
    Purgathofer 2007, "A critical review of the Preetham skylight model", WSCG), giving a
    sun : sky horizontal illuminance ratio near 2 : 1 at high sun where measurements give
    4–7 : 1. We keep Preetham's distribution, colour and turbidity dependence and set the
    absolute level so that at turbidity 2.5 the horizontal sky illuminance equals the IES
    clear-sky model E_kh = 0.8 + 15.5 √(sin α) klx (IESNA Lighting Handbook, 9th ed.,
    daylighting chapter; α the sun's elevation). The factor is ≈ 0.4–0.6.
    """
    el = float(np.clip(elevation_deg, 0.5, 90.0))
    target = (0.8 + 15.5 * math.sqrt(math.sin(math.radians(el)))) * 1000.0
    return target / _preetham_illuminance(el, CALIBRATION_TURBIDITY)


def clear_sky(to_sun, *, turbidity: float = 3.0, width: int = 1024, height: int = 512,
              ground_albedo=GROUND_ALBEDO, ground: bool = True, calibrated: bool = True) -> np.ndarray:
    """Preetham 1999 clear sky (sun removed) as an env map.

    Parameters
    ----------
    to_sun : (3,) array-like
        Direction toward the sun (world, +Y up); the sky is defined for elevations ≥ 0
        (lower suns are clamped to the horizon for the sky distribution).
    turbidity : float
        2 … 10.
    width, height : int
        Env map size, 2:1.
    ground_albedo : (3,) floats
        Lambertian ground below the horizon, lit by this sky plus :func:`sun_for`.
    ground : bool
        False leaves the lower hemisphere black.
    calibrated : bool
        Scale the absolute level with :func:`sky_calibration` (default); False gives
        Preetham's own zenith luminance (≈ 2× brighter than measured clear skies).

    Returns
    -------
    (height, width, 3) float32, ≈ cd/m² (linear Rec.709).
    """
    d_sun = _unit(to_sun)
    t = _check_turbidity(turbidity)
    _check_size(width, height)
    theta_s = math.acos(np.clip(d_sun[1], 0.0, 1.0))
    dirs = env_directions(width, height)
    theta = np.arccos(np.clip(dirs[..., 1], 0.0, 1.0))  # lower hemisphere replaced below
    gamma = np.arccos(np.clip(dirs @ d_sun, -1.0, 1.0))
    cY, cx, cy = _preetham_coefficients(t)
    Yz, xz, yz = _preetham_zenith(t, theta_s)
    Y = Yz * _perez(theta, gamma, cY) / _perez(0.0, theta_s, cY)
    x = xz * _perez(theta, gamma, cx) / _perez(0.0, theta_s, cx)
    y = yz * _perez(theta, gamma, cy) / _perez(0.0, theta_s, cy)
    env = np.maximum(xyY_to_rec709(x, y, np.maximum(Y, 0.0)), 0.0)
    above = dirs[..., 1] >= 0
    env[~above] = 0.0
    if calibrated:
        env *= sky_calibration(math.degrees(math.asin(np.clip(d_sun[1], 0.0, 1.0))))
    if ground:
        e_h = sky_illuminance(env)
        if d_sun[1] > -0.0087:
            sun = sun_for(d_sun, turbidity=t)
            e_h = e_h + np.asarray(sun.irradiance) * max(d_sun[1], 0.0)
        env = _add_ground(env, dirs, e_h, ground_albedo)
    return env.astype(np.float32)


def overcast_sky(*, width: int = 1024, height: int = 512, zenith: float = 6000.0,
                 ground_albedo=GROUND_ALBEDO, ground: bool = True,
                 white_xy: tuple[float, float] = D65_XY) -> np.ndarray:
    """CIE standard overcast sky L(θ) = Lz (1 + 2 cos θ) / 3 (Moon & Spencer 1942).

    Horizontal illuminance is 7π/9 · Lz (≈ 14.7 klx for the default Lz = 6000 cd/m²).
    The colour is ``white_xy`` (D65 by default: overcast daylight is ≈ 6500 K).
    """
    _check_size(width, height)
    if not math.isfinite(zenith) or zenith <= 0:
        raise SkyError(f"sky: overcast zenith luminance must be > 0, got {zenith}")
    dirs = env_directions(width, height)
    cos_t = np.clip(dirs[..., 1], 0.0, 1.0)
    Y = zenith * (1.0 + 2.0 * cos_t) / 3.0
    env = xyY_to_rec709(np.full_like(Y, white_xy[0]), np.full_like(Y, white_xy[1]), Y)
    env[dirs[..., 1] < 0] = 0.0
    if ground:
        env = _add_ground(env, dirs, sky_illuminance(env), ground_albedo)
    return env.astype(np.float32)


def paint_sun(env: np.ndarray, sun: Sun, *, supersample: int = 8) -> np.ndarray:
    """A copy of ``env`` with the sun's disk added, conserving its irradiance exactly.

    Pixels whose footprint meets the disk get radiance in proportion to the fraction of the
    footprint the disk covers (``supersample``² samples per pixel), then the whole disk is
    rescaled so that Σ L_i Ω_i = ``sun.irradiance`` per channel (with the map's own
    per-pixel solid angles, :func:`rigs.lighting.env_solid_angles`). When the disk is smaller
    than one pixel it still lands on the nearest pixel with the right energy.
    """
    env = np.array(env, dtype=np.float32, copy=True)
    if env.ndim != 3 or env.shape[2] != 3:
        raise SkyError(f"paint_sun: expected an (H, W, 3) env map, got shape {env.shape}")
    h, w = env.shape[:2]
    d = np.asarray(sun.to_sun)
    r = math.radians(sun.angular_diameter_deg) / 2
    cos_r = math.cos(r)
    col, row = direction_to_pixel(d, w, h)
    # pixel half-extent in columns grows toward the poles
    st = max(math.sin(math.acos(np.clip(d[1], -1, 1))), 1e-6)
    half_c = int(math.ceil(r / (2 * math.pi / w) / st)) + 2
    half_r = int(math.ceil(r / (math.pi / (h - 1)))) + 2
    rows = np.arange(int(round(float(row))) - half_r, int(round(float(row))) + half_r + 1)
    rows = rows[(rows >= 0) & (rows < h)]
    cols = np.arange(int(round(float(col))) - half_c, int(round(float(col))) + half_c + 1) % w
    cols = np.unique(cols)
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    rr, cc, orr, occ = np.meshgrid(rows, cols, offs, offs, indexing="ij")
    dirs = pixel_to_direction(cc + occ, np.clip(rr + orr, 0, h - 1), w, h)
    frac = (dirs @ d >= cos_r).mean(axis=(2, 3))  # (len(rows), len(cols))
    if frac.sum() == 0:  # disk smaller than a sample: the nearest pixel takes it
        frac = np.zeros_like(frac)
        ir = int(np.argmin(np.abs(rows - row)))
        ic = int(np.argmin(np.abs(((cols - col + w / 2) % w) - w / 2)))
        frac[ir, ic] = 1.0
    omega = env_solid_angles(w, h)[rows, 0][:, None]
    weight = frac / float((frac * omega).sum())  # Σ weight·Ω = 1
    irr = np.asarray(sun.irradiance, dtype=np.float64)
    env[np.ix_(rows, cols)] += (weight[..., None] * irr).astype(np.float32)
    return env


# --------------------------------------------------------------------------- presets

@dataclass
class Lighting:
    """One lighting condition: sky env (sun removed), the sun (or None), provenance."""

    name: str
    env: np.ndarray
    sun: Sun | None
    meta: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: str | os.PathLike) -> dict[str, Path | None]:
        """Write ``env.exr`` (sun removed) and ``sun.json`` (only when there is a sun)."""
        from calibrate.exr import write_exr

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        attrs = {"unlight_lighting": self.name,
                 "unlight_meta": to_jsonable(self.meta)}
        env_path = write_exr(out / "env.exr", self.env, attributes=attrs)
        sun_path = None
        if self.sun is not None:
            sun_path = out / "sun.json"
            save_sun(sun_path, self.sun, source=f"sim.sky:{self.name}")
        return {"env": env_path, "sun": sun_path}

    def env_with_sun(self) -> np.ndarray:
        return paint_sun(self.env, self.sun) if self.sun is not None else self.env.copy()


# name → (kind, local date-time at the site (UTC+3), turbidity)
PRESETS: dict[str, dict[str, Any]] = {
    "sunny-morning": {"kind": "clear", "local": "2004-06-15T09:30:00", "turbidity": 2.5},
    "sunny-afternoon": {"kind": "clear", "local": "2004-06-15T16:30:00", "turbidity": 2.8},
    "hazy": {"kind": "clear", "local": "2004-06-15T13:00:00", "turbidity": 6.5},
    "sunset": {"kind": "clear", "local": "2004-06-15T20:00:00", "turbidity": 3.0},
    "overcast": {"kind": "overcast", "zenith": 6000.0},
}


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)


def clear_lighting(to_sun, *, turbidity: float = 3.0, width: int = 1024, height: int = 512,
                   name: str = "clear", ground_albedo=GROUND_ALBEDO, meta: dict | None = None) -> Lighting:
    """A Preetham sky plus its sun for a given sun direction."""
    d = _unit(to_sun)
    env = clear_sky(d, turbidity=turbidity, width=width, height=height, ground_albedo=ground_albedo)
    sun = sun_for(d, turbidity=turbidity)
    from calibrate.ephemeris import azimuth_elevation

    az, el = azimuth_elevation(d)
    m = {"model": "Preetham1999 (level: IES clear sky, see sky_calibration)", "turbidity": float(turbidity),
         "sun_azimuth_deg": az, "sun_elevation_deg": el, "ground_albedo": list(map(float, ground_albedo))}
    m.update(meta or {})
    e_sky = sky_illuminance(env)
    m["sky_illuminance_lux"] = float(e_sky[1])
    m["sun_illuminance_horizontal_lux"] = float(sun.irradiance[1] * max(d[1], 0.0))
    return Lighting(name, env, sun, m)


def lighting(name: str, *, width: int = 1024, height: int = 512, site: dict | None = None) -> Lighting:
    """A named lighting preset of the virtual world (see :data:`PRESETS`).

    Sunny presets place the sun with :func:`calibrate.ephemeris.sun_position` for the site
    (default: the Acropolis, Athens, UTC+3 in June) at the preset's local time.

    Raises
    ------
    SkyError
        Unknown preset name (the message lists the known ones).
    """
    if name not in PRESETS:
        raise SkyError(f"sky: unknown lighting preset {name!r} (known: {', '.join(PRESETS)})")
    p = PRESETS[name]
    site = {**ATHENS, **(site or {})}
    if p["kind"] == "overcast":
        env = overcast_sky(width=width, height=height, zenith=p["zenith"])
        return Lighting(name, env, None, {"model": "CIE overcast (Moon & Spencer 1942)",
                                          "zenith_cd_m2": p["zenith"],
                                          "sky_illuminance_lux": float(sky_illuminance(env)[1])})
    from calibrate.ephemeris import sun_position

    local = datetime.fromisoformat(p["local"]).replace(
        tzinfo=timezone(timedelta(hours=site["utc_offset_h"])))
    pos = sun_position(local, site["latitude_deg"], site["longitude_deg"], elevation_m=site["elevation_m"])
    return clear_lighting(pos.to_sun, turbidity=p["turbidity"], width=width, height=height, name=name,
                          meta={"when": local.isoformat(), "site": site})
