"""Probe orientation: every env map and sun in the world frame.

``unlight calibrate session`` unwraps the mirror sphere with the probe camera it was given.
Where that camera's world pose is known — the shot record's ``cameras`` (the virtual rig
records it) — the recovered sky and sun are already in the world frame and are kept as they
are. In the field the probe camera's heading is usually unknown: its board is levelled (the
probe frame's up is the world's +Y), so only the **yaw** about +Y is missing, and the sun
fixes it:

- the ephemeris (:mod:`calibrate.ephemeris`: site latitude/longitude from the rig snapshot,
  the shot's UTC time) gives the sun's direction in the world;
- the black sphere's highlight (``sun.json``'s ``to_sun``) gives it in the probe's frame;
- the yaw is the difference of their azimuths about +Y; the difference of their elevations
  (which no yaw can remove) is the **residual**: a board that was not level, a wrong clock or
  site, or a highlight that was not the sun. It is reported per shot.

The env map is resampled (bilinear, :func:`rigs.lighting.sample_env`, docs/conventions.md
"Environment map") into the world frame, the ``mask`` channel with it, and ``to_sun`` rotated.
An overcast shot (no sun) takes the yaw of a sunny shot of the same session (the probe stays
put), or an explicit ``--probe-yaw``.

Public objects: :func:`rotation_y`, :func:`yaw_from_sun`, :func:`rotate_env`,
:func:`shot_time`, :class:`ProbeOrientationError`.
"""

from __future__ import annotations

import datetime as _dt
import math
from typing import Any

import numpy as np

from rigs.errors import UnlightError
from rigs.lighting import env_directions, sample_env


class ProbeOrientationError(UnlightError):
    """A probe's lighting cannot be put in the world frame (no pose, no sun, no time)."""


def rotation_y(yaw_deg: float) -> np.ndarray:
    """The rotation by ``yaw_deg`` about +Y (right-handed: +Z turns toward +X)."""
    a = math.radians(yaw_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def yaw_from_sun(to_sun_probe: np.ndarray, to_sun_world: np.ndarray) -> tuple[float, float]:
    """The yaw (degrees, about +Y) taking the probe frame's sun onto the world's, and the
    residual angle (degrees) left after it: the elevation mismatch.

    ``rotation_y(yaw) @ to_sun_probe`` has the azimuth of ``to_sun_world``.
    """
    p = np.asarray(to_sun_probe, np.float64) / np.linalg.norm(to_sun_probe)
    w = np.asarray(to_sun_world, np.float64) / np.linalg.norm(to_sun_world)
    if math.hypot(p[0], p[2]) < 1e-6 or math.hypot(w[0], w[2]) < 1e-6:
        raise ProbeOrientationError("the sun is at the zenith: its azimuth cannot fix the probe's yaw")
    yaw = math.degrees(math.atan2(w[0], w[2]) - math.atan2(p[0], p[2]))
    yaw = (yaw + 180.0) % 360.0 - 180.0
    q = rotation_y(yaw) @ p
    resid = math.degrees(math.acos(max(-1.0, min(1.0, float(q @ w)))))
    return yaw, resid


def rotate_env(env: np.ndarray, R: np.ndarray) -> np.ndarray:
    """An env map (H, W, C) given in a frame F, resampled into the frame G = R · F.

    ``out(d) = env(Rᵀ d)`` for every output direction d (bilinear lookups). A yaw that is a
    whole number of columns moves columns exactly (up to float rounding).
    """
    env = np.asarray(env)
    h, w = env.shape[:2]
    d = env_directions(w, h)
    src = d @ np.asarray(R, np.float64)  # (Rᵀ d) for row vectors
    out: np.ndarray = sample_env(env, src)
    return out.astype(env.dtype, copy=False)


def shot_time(shot_rec: dict[str, Any], *, utc_offset_h: float | None = None,
              exif_datetime: str | None = None) -> _dt.datetime | None:
    """The UTC-aware time of a shot: the shot record's ``time``/``time_utc``/``datetime`` (ISO
    with a UTC offset), else an EXIF ``DateTimeOriginal`` (``YYYY:MM:DD HH:MM:SS``, local) with
    the rig site's ``utc_offset_h``; None when neither is known."""
    from calibrate.session import shot_time as journal_time

    t, key = journal_time(shot_rec)
    if t is not None and key != "started":  # the laptop's clock is not the camera's shot time
        return t
    if exif_datetime and utc_offset_h is not None:
        try:
            t = _dt.datetime.strptime(exif_datetime.strip()[:19], "%Y:%m:%d %H:%M:%S")
        except ValueError:
            return None
        return t.replace(tzinfo=_dt.timezone(_dt.timedelta(hours=float(utc_offset_h))))
    return None
