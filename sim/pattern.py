"""A procedural test pattern: what the virtual cameras photograph when the renderer is missing.

The virtual world renders its radiance with Mitsuba and caches it as OpenEXR
(:mod:`sim.render`). A field laptop installs neither (``capture`` needs only the core
dependencies), yet ``unlight capture run --simulate`` must still exercise the whole capture
path with real DNG frames. So :class:`sim.world.VirtualWorld` falls back — saying so once on
stderr and recording it in each shot's record — to this pattern, computed with numpy alone
and exposed by the same sensor model (:mod:`sim.sensor`) into the same DNG files:

- above the horizon, the lighting's sky (its env map, sun removed, sampled along each
  pixel's ray; :func:`rigs.lighting.sample_env`);
- below it, flat ground (y = 0) in a checkerboard of :data:`CHECKER_M`-metre squares of
  albedo :data:`CHECKER_ALBEDO` — a Lambertian surface under the sky's horizontal irradiance
  plus the sun's, unshadowed: ``L = ρ (E_sky + E_sun · max(0, sun_y)) / π``.

Units are those of :mod:`sim.sky` (≈ cd/m²), so the rig's brackets expose it sensibly. The
temple is not in it, nor the probe spheres, nor the sun's disk (smaller than a pixel of these
views): it is a test pattern for the capture path, not ground truth for calibrate or solve.

Public objects: :func:`pattern_radiance`, :data:`CHECKER_M`, :data:`CHECKER_ALBEDO`.
"""

from __future__ import annotations

import math

import numpy as np

from rigs.camera import Camera
from rigs.errors import SimError
from rigs.lighting import sample_env

#: side of a ground checker square (metres)
CHECKER_M = 1.0
#: linear Rec.709 albedo of the dark and the light squares
CHECKER_ALBEDO = ((0.12, 0.11, 0.10), (0.45, 0.43, 0.40))


def pattern_radiance(camera: Camera, lighting) -> np.ndarray:
    """The test pattern's radiance seen by ``camera`` under ``lighting``.

    Parameters
    ----------
    camera : rigs.camera.Camera
        Its pose and intrinsics (world frame: metres, +Y up).
    lighting : sim.sky.Lighting
        ``env`` (H, 2H, 3) float32 sky with the sun removed, and ``sun`` (or None).

    Returns
    -------
    (camera.height, camera.width, 3) float32
        Scene radiance (≈ cd/m², linear Rec.709).

    Raises
    ------
    SimError
        The camera is below the ground.
    """
    from sim.sky import sky_illuminance

    origin, d = camera.rays()
    origin = np.asarray(origin, np.float64)
    if origin[1] <= 0:
        raise SimError(f"test pattern: the camera is at height {origin[1]:.3g} m, not above the ground")
    img = sample_env(np.asarray(lighting.env, np.float32), d).astype(np.float64)
    ground = d[:, 1] < 0
    if ground.any():
        e = sky_illuminance(lighting.env).astype(np.float64)
        sun = lighting.sun
        if sun is not None:
            e = e + np.asarray(sun.irradiance, np.float64) * max(float(sun.direction[1]), 0.0)
        t = -origin[1] / d[ground, 1]
        p = origin[None, :] + t[:, None] * d[ground]
        light = (np.floor(p[:, 0] / CHECKER_M) + np.floor(p[:, 2] / CHECKER_M)).astype(np.int64) % 2
        rho = np.asarray(CHECKER_ALBEDO, np.float64)[light]
        img[ground] = rho * e[None, :] / math.pi
    return img.reshape(camera.height, camera.width, 3).astype(np.float32)
