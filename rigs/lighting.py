"""The lighting conventions shared by sim, calibrate and solve (docs/conventions.md, "Environment
map" and "Sun").

``env.exr`` is equirectangular 2:1 in Mitsuba 3's ``envmap`` convention (world frame, +Y up):
for a unit direction d = (x, y, z) toward the sky and a W×H map,
θ = arccos(y), φ = atan2(x, −z) mod 2π, col = φ/(2π)·W − ½, row = θ/π·(H − 1): columns are
cell-centred and wrap, rows are vertex-centred (row 0 the zenith, row H−1 the nadir); the
middle column looks along +Z, column W/4 along +X. Lookups are bilinear.

``sun.json``: ``{"to_sun": [x, y, z], "angular_diameter_deg": 0.53, "irradiance": [r, g, b]}``,
irradiance on a surface facing the sun in HDR units × sr (Mitsuba ``directional``).

Public objects
--------------
- :func:`direction_to_pixel`, :func:`pixel_to_direction`, :func:`env_directions`
- :func:`sample_env` (bilinear, wrapping columns), :func:`env_solid_angles`
- :class:`Sun`, :func:`load_sun`, :func:`save_sun`
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from rigs.atomic import atomic_write_json
from rigs.errors import UnlightError
from rigs.jsonio import read_json

SUN_ANGULAR_DIAMETER_DEG = 0.53
#: the largest angular diameter a sun.json may give (a disk light larger than this is not a sun)
MAX_SUN_ANGULAR_DIAMETER_DEG = 20.0


class LightingError(UnlightError):
    """An env map or sun.json is invalid."""


def direction_to_pixel(d: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(col, row) float pixel coordinates of unit directions ``d`` (..., 3) in an env map."""
    d = np.asarray(d, dtype=np.float64)
    y = np.clip(d[..., 1], -1.0, 1.0)
    theta = np.arccos(y)
    phi = np.mod(np.arctan2(d[..., 0], -d[..., 2]), 2 * np.pi)
    col = phi / (2 * np.pi) * width - 0.5
    row = theta / np.pi * (height - 1)
    return col, row


def pixel_to_direction(col: np.ndarray, row: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit directions (..., 3) of env-map pixel coordinates (inverse of direction_to_pixel)."""
    col = np.asarray(col, dtype=np.float64)
    row = np.asarray(row, dtype=np.float64)
    phi = (col + 0.5) / width * 2 * np.pi
    theta = row / (height - 1) * np.pi
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1)


def env_directions(width: int, height: int) -> np.ndarray:
    """(H, W, 3) unit directions of every env-map pixel centre."""
    jj, ii = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return pixel_to_direction(jj, ii, width, height)


def env_solid_angles(width: int, height: int) -> np.ndarray:
    """(H, 1) solid angle (sr) each pixel of a row stands for (rows are vertex-centred, so
    the first and last rows cover half a band). Sums to 4π over the map."""
    dtheta = np.pi / (height - 1)
    theta = np.arange(height) * dtheta
    lo = np.clip(theta - dtheta / 2, 0, np.pi)
    hi = np.clip(theta + dtheta / 2, 0, np.pi)
    band = 2 * np.pi * (np.cos(lo) - np.cos(hi))
    out: np.ndarray = (band / width)[:, None]
    return out


def sample_env(env: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an env map (H, W, C) along unit directions d (..., 3) → (..., C)."""
    env = np.asarray(env)
    h, w = env.shape[:2]
    col, row = direction_to_pixel(d, w, h)
    row = np.clip(row, 0, h - 1)
    c0 = np.floor(col)
    r0 = np.clip(np.floor(row), 0, h - 2)
    fc = (col - c0)[..., None]
    fr = (row - r0)[..., None]
    c0 = c0.astype(np.int64) % w
    c1 = (c0 + 1) % w
    r0 = r0.astype(np.int64)
    r1 = r0 + 1
    top = env[r0, c0] * (1 - fc) + env[r0, c1] * fc
    bot = env[r1, c0] * (1 - fc) + env[r1, c1] * fc
    out: np.ndarray = (top * (1 - fr) + bot * fr).astype(env.dtype, copy=False)
    return out


@dataclass(frozen=True)
class Sun:
    """A distant sun: direction toward it, angular diameter, irradiance (HDR units × sr)."""

    to_sun: tuple[float, float, float]
    irradiance: tuple[float, float, float]
    angular_diameter_deg: float = SUN_ANGULAR_DIAMETER_DEG

    def __post_init__(self) -> None:
        v = np.asarray(self.to_sun, dtype=np.float64)
        n = float(np.linalg.norm(v))
        if not np.all(np.isfinite(v)) or n == 0:
            raise LightingError(f"sun: to_sun must be a finite non-zero vector, got {self.to_sun}")
        object.__setattr__(self, "to_sun", tuple(float(x) for x in v / n))
        irr = tuple(float(x) for x in self.irradiance)
        if len(irr) != 3 or not all(math.isfinite(x) and x >= 0 for x in irr):
            raise LightingError(f"sun: irradiance must be 3 finite values >= 0, got {self.irradiance}")
        object.__setattr__(self, "irradiance", irr)
        a = float(self.angular_diameter_deg)
        if not (math.isfinite(a) and 0 < a <= MAX_SUN_ANGULAR_DIAMETER_DEG):
            raise LightingError(f"sun: angular_diameter_deg must be in (0, {MAX_SUN_ANGULAR_DIAMETER_DEG:g}], "
                                f"got {self.angular_diameter_deg!r}")

    @property
    def direction(self) -> np.ndarray:
        return np.asarray(self.to_sun)

    @property
    def solid_angle_sr(self) -> float:
        r = math.radians(self.angular_diameter_deg) / 2
        return 2 * math.pi * (1 - math.cos(r))

    @property
    def radiance(self) -> np.ndarray:
        """Mean radiance of the (uniform) disk: irradiance / solid angle."""
        return np.asarray(self.irradiance) / self.solid_angle_sr

    @property
    def elevation_deg(self) -> float:
        return math.degrees(math.asin(max(-1.0, min(1.0, self.to_sun[1]))))

    def to_dict(self) -> dict[str, Any]:
        return {"to_sun": list(self.to_sun), "angular_diameter_deg": self.angular_diameter_deg,
                "irradiance": list(self.irradiance)}


def _finite(x: float) -> bool:
    """``x`` is a finite float (an integer too large for a float is not)."""
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def load_sun(path: str | os.PathLike[str]) -> Sun:
    """Read sun.json; :class:`LightingError` names the file and the key."""
    src = os.fspath(path)
    doc = read_json(path, error=LightingError, what="sun file")
    for k in ("to_sun", "irradiance"):
        if k not in doc:
            raise LightingError(f"{src}: {k}: missing required key")
        v = doc[k]
        if not isinstance(v, list) or len(v) != 3:
            raise LightingError(f"{src}: {k}: expected [x, y, z] / [r, g, b], got {v!r}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise LightingError(f"{src}: {k}[{i}]: expected a number, got {x!r}")
            if not _finite(x):
                raise LightingError(f"{src}: {k}[{i}]: expected a finite number, got {x!r}")
    ang = doc.get("angular_diameter_deg", SUN_ANGULAR_DIAMETER_DEG)
    if isinstance(ang, bool) or not isinstance(ang, (int, float)) or not _finite(ang) \
            or not 0 < float(ang) <= MAX_SUN_ANGULAR_DIAMETER_DEG:
        raise LightingError(f"{src}: angular_diameter_deg: expected a number in "
                            f"(0, {MAX_SUN_ANGULAR_DIAMETER_DEG:g}] degrees, got {ang!r}")
    try:
        t, e = [float(x) for x in doc["to_sun"]], [float(x) for x in doc["irradiance"]]
        return Sun((t[0], t[1], t[2]), (e[0], e[1], e[2]), float(ang))
    except (TypeError, ValueError, OverflowError) as exc:
        raise LightingError(f"{src}: {exc}") from None
    except LightingError as exc:
        raise LightingError(f"{src}: {str(exc).removeprefix('sun: ')}") from None


def save_sun(path: str | os.PathLike[str], sun: Sun, **extra: Any) -> None:
    """Write sun.json atomically (extra keys, e.g. provenance, are kept alongside)."""
    atomic_write_json(path, {**sun.to_dict(), **extra})
