"""The virtual temple photographed for photogrammetry: views on rings, 8-bit photos, true cameras.

A photogrammetry campaign walks around the building with overlapping shots, about 15° of
azimuth apart. :func:`render_sfm_views` places ``n`` viewpoints on one ring around the
temple (two rings, the second higher up and looking down, when ``n`` > 24) and renders each
with the world's Mitsuba renderer: the first shot's sun as a ``directional`` emitter, path
traced direct light with hard shadows (:func:`sim.render.render_structure`), plus the sky as
a fill light, the albedo (Mitsuba's ``aov`` integrator) times the env's mean radiance. That
has no noise at a few samples per pixel, as a camera's JPEG would have none (SIFT needs the
structure, not converged inter-reflections; both renders are cached). The LDR photos are
what a camera's JPEG engine would write: an exposure chosen from the render (its 99th
luminance percentile at 0.9), the sRGB encoding, 8 bits (:func:`scene.sfm.to_srgb8`). The
true cameras are returned, so tests can check structure-from-motion against them
(``unlight demo --poses sfm`` uses it too).

Public objects: :func:`render_sfm_views`, :func:`ring_cameras`, :data:`RINGS`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from rigs.camera import Camera, intrinsics, look_at
from rigs.errors import SimError

#: ring radius (m), camera heights (m) and the point the cameras look at, per ring
RINGS = ((24.0, 1.6, (0.0, 3.6, 0.0)), (20.0, 8.0, (0.0, 2.5, 0.0)))
HFOV_DEG = 55.0


def ring_cameras(n: int, width: int, height: int, *, hfov_deg: float = HFOV_DEG,
                 start_deg: float = 7.5) -> list[Camera]:
    """``n`` cameras evenly on one ring (n ≤ 24) or two (n > 24), looking at the temple."""
    if not isinstance(n, int) or n < 2:
        raise SimError(f"sfm views: n must be an integer >= 2, got {n!r}")
    rings = 1 if n <= 24 else 2
    per = [n // rings + (1 if r < n % rings else 0) for r in range(rings)]
    K = intrinsics(width, height, hfov_deg)
    cams = []
    for r, m in enumerate(per):
        radius, h, target = RINGS[r]
        for k in range(m):
            az = math.radians(start_deg + 360.0 * k / m + (180.0 / m if r else 0.0))
            eye = np.array([radius * math.sin(az), h, -radius * math.cos(az)])
            cams.append(Camera(int(width), int(height), K.copy(), look_at(eye, np.asarray(target, np.float64))))
    return cams


def _render_view(world, cam: Camera, sun, sky: np.ndarray, *, spp: int, max_depth: int, seed: int) -> np.ndarray:
    """Sun (directional, path traced) + sky fill (albedo × the sky's mean radiance), cached."""
    from solve.scene import load_scene, mesh_dict, render, scene_dict
    from sim.render import RENDER_VERSION, render_structure
    from solve.variant import use_variant

    if sun is not None and max(sun.irradiance) > 0:
        lit = render_structure(world.mesh_path, world.albedo, cam, None, sun, spp=spp, max_depth=max_depth,
                               seed=seed, sun_as_disk=False, cache=world.cache)
    else:
        lit = np.zeros((cam.height, cam.width, 3), np.float32)
    key = world.cache.key("sfm-albedo", RENDER_VERSION, use_variant(), world.mesh_path, world.albedo,
                          cam.to_dict(), spp, seed)
    alb = world.cache.get(key)
    if alb is None:
        d = scene_dict(shapes={"temple": mesh_dict(world.mesh_path, albedo=world.albedo, filter_type="nearest")},
                       cameras=[cam], sun=sun, spp=spp, seed=seed,
                       integrator={"type": "aov", "aovs": "albedo:albedo"})
        alb = render(load_scene(d), sensor=0, spp=spp, seed=seed)
        world.cache.put(key, alb, {"kind": "sfm-albedo", "spp": spp})
    return lit + alb * sky[None, None, :]


def render_sfm_views(world, n: int, *, width: int, height: int, out_dir: str | os.PathLike[str],
                     spp: int = 4, max_depth: int = 2, lighting: str | None = None,
                     fmt: str = "png", upsample: int = 1, progress=None) -> dict[str, Camera]:
    """Render ``n`` photogrammetry views of ``world`` into ``out_dir``.

    Parameters
    ----------
    world : sim.world.VirtualWorld
    n : number of views (see :func:`ring_cameras`)
    width, height : the photos' size in pixels
    out_dir : folder for ``sfm_000.png`` … (created)
    spp, max_depth : samples per pixel and path length of the renders
    lighting : lighting preset (default: the world's first shot's)
    fmt : ``"png"`` or ``"jpg"`` (quality 95)
    upsample : render at (width/upsample, height/upsample) and resize up by bicubic
        interpolation (for benchmarks at sizes the renderer is too slow for; 1 = none)
    progress : callable(done, total), optional

    Returns
    -------
    {photo stem: Camera} — the true cameras (world frame), stems ``sfm_000`` …
    """
    import cv2

    from scene.sfm import to_srgb8

    if fmt not in ("png", "jpg"):
        raise SimError(f"sfm views: fmt must be png or jpg, got {fmt!r}")
    if width % upsample or height % upsample:
        raise SimError(f"sfm views: {width}×{height} is not a multiple of upsample {upsample}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    L = world.lighting_named(lighting) if lighting else world.lighting(0)
    sky = np.asarray(L.env, np.float32).reshape(-1, 3).mean(axis=0)
    cams = ring_cameras(n, width, height)
    truth: dict[str, Camera] = {}
    for i, cam in enumerate(cams):
        rc = cam.scaled(1.0 / upsample) if upsample > 1 else cam
        img = _render_view(world, rc, L.sun, sky, spp=spp, max_depth=max_depth, seed=i)
        if upsample > 1:
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_CUBIC)
        ldr = to_srgb8(img)
        stem = f"sfm_{i:03d}"
        path = out / f"{stem}.{fmt}"
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
        if not cv2.imwrite(str(path), ldr[:, :, ::-1], params):
            raise SimError(f"{path}: cannot write the photo")
        truth[stem] = cam
        if progress is not None:
            progress(i + 1, len(cams))
    return truth
