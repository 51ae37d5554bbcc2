"""Mitsuba 3 scene building: OpenCV cameras, env + sun emitters, the textured diffuse mesh.

The solver, the virtual world (sim) and the probe renderer all build their scenes here, so
the conventions of docs/conventions.md ("Mitsuba 3.9") live in one place:

- Perspective sensor: Mitsuba's camera frame is x left, y up, z forward; OpenCV's is x right,
  y down: ``to_world = world_from_camera @ diag(-1, -1, 1, 1)``. ``fov_axis="x"``,
  ``fov = 2·atan(W / (2·fx))`` (square pixels only), ``principal_point_offset_x =
  (W/2 − (cx + 0.5)) / W``, ``…_y = (H/2 − (cy + 0.5)) / H``.
- PLY meshes are loaded with ``flip_tex_coords=True`` (our textures store v up, row 0 = v≈1;
  the bitmap texture puts internal uv (0, 0) at row 0), OBJ with the default (it flips).
- The env map is the Mitsuba ``envmap`` as is (identity transform); the sun is a
  ``directional`` emitter with ``direction = −to_sun`` and ``irradiance`` from sun.json
  (:func:`sun_dict`), or, for ground truth, a real 0.53° disk: a far-away ``disk`` with an
  ``area`` emitter of radiance irradiance / solid angle (:func:`sun_disk_dict`), which — unlike
  a delta light — is seen in mirrors and casts penumbrae.
- Everything is validated in Python before :func:`load_scene` hands it to ``mi.load_dict``
  (which can crash the process on a malformed dict).

Public objects
--------------
:func:`sensor_dict`, :func:`envmap_dict`, :func:`sun_dict`, :func:`sun_disk_dict`,
:func:`mesh_dict`, :func:`bitmap_dict`, :func:`scene_dict`, :func:`load_scene`, :func:`render`,
:class:`SceneError`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rigs.camera import Camera
from rigs.errors import SolveError
from rigs.lighting import Sun
from solve.variant import use_variant

SUN_DISK_DISTANCE_M = 1.0e4


class SceneError(SolveError):
    """A scene (scene.json, a mesh, a texture, a camera) cannot be built."""


def _mi():
    use_variant()
    import mitsuba as mi

    return mi


def _matrix(m: np.ndarray):
    mi = _mi()
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def sensor_dict(camera: Camera, *, spp: int = 64, sampler: str = "multijitter", seed: int = 0,
                rfilter: str = "box", near_clip: float = 0.01, far_clip: float = 1.0e5) -> dict:
    """A Mitsuba ``perspective`` sensor reproducing an OpenCV pinhole camera exactly.

    Parameters
    ----------
    camera : rigs.camera.Camera
        Square pixels and no skew (Mitsuba cannot express fx ≠ fy); distortion is ignored
        (undistort photos first).
    spp : int
        Samples per pixel (``multijitter`` rounds counts it cannot factor: use 16, 36, 64, 256).
    rfilter : str
        Reconstruction filter: ``"box"`` keeps a pixel's value the mean over its square.

    Raises
    ------
    SceneError
        Non-square pixels, skew, or a non-positive size.
    """
    fx, fy = camera.fx, camera.fy
    if abs(fx - fy) > 1e-6 * fx:
        raise SceneError(f"camera: fx ({fx:g}) != fy ({fy:g}): Mitsuba needs square pixels")
    if abs(camera.K[0, 1]) > 1e-9:
        raise SceneError("camera: skew is not supported by Mitsuba's perspective sensor")
    if not isinstance(spp, int) or spp < 1:
        raise SceneError(f"spp must be a positive integer, got {spp!r}")
    W, H = int(camera.width), int(camera.height)
    fov = math.degrees(2 * math.atan(W / (2 * fx)))
    to_world = np.asarray(camera.world_from_camera, dtype=np.float64) @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": fov,
        "principal_point_offset_x": (W / 2 - (camera.cx + 0.5)) / W,
        "principal_point_offset_y": (H / 2 - (camera.cy + 0.5)) / H,
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "to_world": _matrix(to_world),
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
        "film": {
            "type": "hdrfilm",
            "width": W,
            "height": H,
            "pixel_format": "rgb",
            "component_format": "float32",
            "rfilter": {"type": rfilter},
        },
    }


def _check_image(a: np.ndarray, what: str, channels: int = 3) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 3 or a.shape[2] != channels:
        raise SceneError(f"{what}: expected an (H, W, {channels}) array, got shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise SceneError(f"{what}: image too small {a.shape[:2]}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        raise SceneError(f"{what}: contains NaN or infinite values")
    if np.any(a < 0):
        raise SceneError(f"{what}: contains negative values")
    return a


def bitmap_dict(image: np.ndarray | str | os.PathLike, *, filter_type: str = "bilinear",
                raw: bool = True, wrap_mode: str = "clamp") -> dict:
    """A Mitsuba ``bitmap`` texture from an (H, W, 3) linear float array or an EXR path."""
    mi = _mi()
    if filter_type not in ("bilinear", "nearest"):
        raise SceneError(f"texture filter_type must be 'bilinear' or 'nearest', got {filter_type!r}")
    if isinstance(image, (str, os.PathLike)):
        from calibrate.exr import read_exr

        image, _ = read_exr(image)
    a = _check_image(image, "texture")
    return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": raw, "filter_type": filter_type,
            "wrap_mode": wrap_mode}


def envmap_dict(env: np.ndarray | str | os.PathLike, *, scale: float = 1.0) -> dict:
    """A Mitsuba ``envmap`` (identity transform: the env.exr convention of docs/conventions.md) from an
    equirectangular (H, W=2H, 3) float array or an EXR path."""
    mi = _mi()
    if isinstance(env, (str, os.PathLike)):
        from calibrate.exr import read_exr

        env, _ = read_exr(env)
    a = _check_image(env, "env map")
    if a.shape[1] != 2 * a.shape[0]:
        raise SceneError(f"env map: expected width = 2 × height, got {a.shape[1]}×{a.shape[0]}")
    if not np.any(a > 0):
        raise SceneError("env map: all black (Mitsuba cannot sample an all-zero envmap)")
    return {"type": "envmap", "bitmap": mi.Bitmap(a), "scale": float(scale)}


def sun_dict(sun: Sun) -> dict:
    """The sun as Mitsuba's ``directional`` emitter (delta light: hard shadows)."""
    d = -np.asarray(sun.to_sun, dtype=np.float64)
    return {"type": "directional", "direction": [float(x) for x in d],
            "irradiance": {"type": "rgb", "value": [float(x) for x in sun.irradiance]}}


def sun_disk_dict(sun: Sun, *, distance_m: float = SUN_DISK_DISTANCE_M) -> dict:
    """The sun as a real disk: a far ``disk`` shape with a uniform ``area`` emitter.

    The disk subtends ``sun.angular_diameter_deg`` from the origin and its radiance is
    irradiance / solid angle, so a surface facing it receives ``sun.irradiance``. Use it for
    ground truth: it is seen in mirrors and casts penumbrae (a ``directional`` light is not).
    """
    mi = _mi()
    s = np.asarray(sun.to_sun, dtype=np.float64)
    half = math.radians(sun.angular_diameter_deg) / 2
    radius = distance_m * math.tan(half)
    # disk: unit disk in the xy-plane, normal +z; point its normal at the scene (−to_sun)
    z = -s
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2] = x * radius, y * radius, z
    M[:3, 3] = s * distance_m
    radiance = np.asarray(sun.irradiance, dtype=np.float64) / sun.solid_angle_sr
    return {
        "type": "disk",
        "to_world": mi.ScalarTransform4f(M.tolist()),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [float(v) for v in radiance]}},
        # the disk's back side must not block anything: it only emits toward the scene
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
    }


def mesh_dict(path: str | os.PathLike, *, albedo: np.ndarray | str | os.PathLike | float
              | tuple[float, float, float] | None = None, filter_type: str = "bilinear",
              bsdf: dict | None = None, face_normals: bool = False) -> dict:
    """A mesh shape (PLY or OBJ with UVs, world frame) with a diffuse albedo.

    Parameters
    ----------
    path : path-like
        ``.ply`` (loaded with ``flip_tex_coords=True``) or ``.obj`` (Mitsuba's default flip).
    albedo : (H, W, 3) array, EXR path, scalar or RGB, optional
        The diffuse reflectance; an array/texture follows the texture convention of docs/conventions.md.
    bsdf : dict, optional
        A full BSDF dict instead of the diffuse albedo.
    """
    p = Path(path)
    if not p.is_file():
        raise SceneError(f"{p}: no such mesh file")
    ext = p.suffix.lower()
    if ext not in (".ply", ".obj"):
        raise SceneError(f"{p}: mesh must be .ply or .obj, got {ext!r}")
    d: dict[str, Any] = {"type": ext[1:], "filename": str(p), "face_normals": bool(face_normals)}
    if ext == ".ply":
        d["flip_tex_coords"] = True
    if bsdf is not None:
        d["bsdf"] = bsdf
    else:
        d["bsdf"] = {"type": "diffuse", "reflectance": _reflectance(albedo, filter_type)}
    return d


def _reflectance(albedo, filter_type: str) -> dict:
    if albedo is None:
        albedo = 0.5
    if isinstance(albedo, (int, float)):
        v = float(albedo)
        if not 0 <= v <= 1:
            raise SceneError(f"albedo must be in [0, 1], got {v}")
        return {"type": "rgb", "value": [v, v, v]}
    if isinstance(albedo, (tuple, list)) and len(albedo) == 3 and all(isinstance(v, (int, float)) for v in albedo):
        if not all(0 <= v <= 1 for v in albedo):
            raise SceneError(f"albedo must be in [0, 1], got {list(albedo)}")
        return {"type": "rgb", "value": [float(v) for v in albedo]}
    return bitmap_dict(albedo, filter_type=filter_type)


def scene_dict(*, shapes: dict[str, dict], cameras: list[Camera] | tuple[Camera, ...] = (),
               env: np.ndarray | str | os.PathLike | None = None, sun: Sun | None = None,
               sun_as_disk: bool = False, max_depth: int = 16, spp: int = 64, seed: int = 0,
               integrator: dict | None = None, hide_emitters: bool = False) -> dict:
    """A whole Mitsuba scene dict: shapes, one sensor per camera, env and sun, integrator.

    Parameters
    ----------
    shapes : dict of id → shape dict (e.g. ``{"building": mesh_dict(...)}``)
    cameras : list of Camera; the k-th is ``mi.render(scene, sensor=k)``
    env : env map array/path (Mitsuba envmap convention) or None
    sun : Sun or None; a ``directional`` emitter, or a disk when ``sun_as_disk``
    max_depth : path length (``path`` integrator; 2 = direct light only)
    """
    if not isinstance(max_depth, int) or max_depth < 1 and max_depth != -1:
        raise SceneError(f"max_depth must be a positive integer or -1, got {max_depth!r}")
    d: dict[str, Any] = {"type": "scene"}
    d["integrator"] = integrator or {"type": "path", "max_depth": int(max_depth),
                                     "hide_emitters": bool(hide_emitters)}
    for k, cam in enumerate(cameras):
        d[f"sensor_{k:03d}"] = sensor_dict(cam, spp=spp, seed=seed)
    for name, shp in shapes.items():
        if not isinstance(shp, dict) or "type" not in shp:
            raise SceneError(f"shape {name!r}: expected a Mitsuba shape dict")
        if name in d:
            raise SceneError(f"shape id {name!r} clashes with another scene entry")
        d[name] = shp
    if env is not None:
        d["env"] = envmap_dict(env)
    if sun is not None:
        if sun_as_disk:
            d["sun"] = sun_disk_dict(sun)
        elif max(sun.irradiance) > 0:
            d["sun"] = sun_dict(sun)
    if env is None and sun is None and not any("emitter" in s for s in shapes.values()):
        raise SceneError("scene has no light (no env, no sun, no emitting shape)")
    return d


def load_scene(d: dict):
    """``mi.load_dict`` after the validation above; Mitsuba errors become SceneError."""
    mi = _mi()
    if not isinstance(d, dict) or d.get("type") != "scene":
        raise SceneError("expected a scene dict (type 'scene')")
    try:
        return mi.load_dict(d)
    except Exception as exc:  # noqa: BLE001 - Mitsuba raises RuntimeError with a multi-line message
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise SceneError(f"Mitsuba could not load the scene: {first}") from None


def render(scene, *, sensor: int = 0, spp: int | None = None, seed: int = 0,
           passes: int = 1, integrator=None, channels: int = 3) -> np.ndarray:
    """Render one sensor; ``passes`` > 1 averages independent passes (``mi.render`` holds
    W·H·spp lanes at once: render high spp in passes).

    Returns
    -------
    (H, W, 3) float32, scene radiance units (``channels``: the film's first ``channels``
    channels, e.g. 6 for RGB and an ``aov`` integrator's three albedo channels).
    """
    mi = _mi()
    if passes < 1:
        raise SceneError(f"passes must be >= 1, got {passes}")
    acc = None
    for p in range(passes):
        # Mitsuba's seed is a uint32: wrap (a no-op for every seed that rendered before)
        img = mi.render(scene, sensor=sensor, spp=spp or 0, seed=(seed * 1000003 + p) & 0xFFFFFFFF,
                        integrator=integrator)  # integrator: None = the scene's own
        a = np.array(img, dtype=np.float64)[..., :channels]
        acc = a if acc is None else acc + a
    return (acc / passes).astype(np.float32)
