"""The probe board of the virtual world: mirror, shiny black and diffuse grey spheres on a
grey board, photographed by the probe camera and rendered with Mitsuba 3 (Debevec et al. 2004).

The board follows the rig's ``[probe]`` description (:class:`rigs.model.ProbeBoard`): its
spheres, listed left to right as the probe camera sees them, rest side by side on a
horizontal grey board in front of the camera. Materials:

- ``mirror``: Mitsuba ``conductor`` (``material = "none"``: a perfect mirror) times the rig's
  ``reflectance`` (0.52 for the Debevec board), or a Fresnel ``conductor`` with the rig's
  complex index (``fresnel = {n, k}``);
- ``black``: Mitsuba ``plastic`` — a smooth dielectric coating over a near-black base
  (diffuse 0.005); the rig's ``reflectance`` (≈ 0.04) is the coating's normal-incidence
  Fresnel reflectance, so the interior index is (1 + √R) / (1 − √R) (1.5 for 0.04);
- ``diffuse``: Mitsuba ``diffuse`` with the rig's ``albedo`` ((0.30, 0.31, 0.32)).

The sun is a real 0.53° disk (:func:`solve.scene.sun_disk_dict`) so that it appears in the
mirror and as the black sphere's highlight, which a delta ``directional`` light would not.

Layout (the ground truth the calibrate tests check against): the middle of the sphere row
lies :data:`PROBE_DISTANCE_M` along the camera's optical axis; the row runs along the camera's
x axis projected onto the horizontal; centres are ``max diameter + SPHERE_GAP_M`` apart; the
board's top is the horizontal plane through the lowest sphere bottom. So the board follows
any camera pose; :func:`default_probe_camera` looks :data:`PITCH_DEG` down at it, which lets
the mirror see the whole sky (the cone it cannot show points 20° below the horizon).

Public objects (stable names; sim/world.py and the calibrate tests call them)
------------------------------------------------------------------------------
- ``default_probe_camera(width=512, height=384, world_from_camera=None, *, hfov_deg=23.0,
  yaw_deg=0.0, position=(0, 1.2, 0)) -> rigs.camera.Camera``: the probe camera; without a
  pose it stands at ``position`` looking ``yaw_deg`` from −Z (0 = toward −Z, the world's
  north) and :data:`PITCH_DEG` down.
- ``render_probe(env, sun, *, camera, board, spp=64, seed=0, sphere_spp=None,
  max_depth=8) -> (H, W, 3) float32``: scene radiance (HDR units) of the probe view;
  ``env`` is an (H, W, 3) array or EXR path (Mitsuba envmap convention), ``sun`` a
  :class:`rigs.lighting.Sun` or None (overcast). Each sphere's crop gets
  ``sphere_spp`` (default 4 × ``spp``) in extra crop passes, so their shading is low-noise.
- ``probe_layout(camera, board) -> ProbeLayout``: the ground-truth geometry — per sphere
  its kind, 3-D centre (world), radius (m), image centre (projection of the 3-D centre),
  apparent radius in pixels (f · tan asin(r / distance)) and its bounding box; the board
  rectangle.
- ``probe_scene_dict(env, sun, *, camera, board, spp, seed, ...) -> dict``: the Mitsuba scene.
- :data:`BOARD_ALBEDO`, :data:`PROBE_DISTANCE_M`, :data:`SPHERE_GAP_M`, :data:`PITCH_DEG`.

Render cost (llvm_ad_rgb on this project's shared 2-core machine): 512 × 384 at 4 spp plus
100 spp on each sphere ≈ 10 s; 1000 × 750 at 4 + 16 ≈ 13 s (wall, under load).

References
----------
Debevec, P., Tchou, C., Gardner, A., Hawkins, T., Poullis, C., Stumpfel, J., Jones, A.,
Yun, N., Einarsson, P., Lundgren, T., Fajardo, M., Martinez, P. (2004). Estimating surface
reflectance properties of a complex scene under captured natural illumination. USC ICT
Technical Report ICT-TR-06.2004 (the probe board, Sec. 3).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from rigs.camera import Camera, intrinsics, look_at
from rigs.errors import SimError
from rigs.lighting import Sun
from rigs.model import ProbeBoard, Sphere

BOARD_ALBEDO = (0.40, 0.40, 0.40)
PROBE_DISTANCE_M = 0.60
SPHERE_GAP_M = 0.025
PITCH_DEG = 20.0
BLACK_BASE_ALBEDO = 0.005
BOARD_MARGIN_M = 0.06
BOARD_DEPTH_M = 0.30
PASS_SAMPLES = 6_000_000


class ProbeRenderError(SimError):
    """The probe board cannot be laid out or rendered (bad board, camera, spp)."""


@dataclass(frozen=True)
class SphereTruth:
    """Ground truth of one sphere of the rendered board."""

    kind: str
    centre_world: np.ndarray  # (3,) metres
    radius_m: float
    centre_px: np.ndarray  # (2,) projection of the 3-D centre (OpenCV pixels)
    radius_px: float  # f · tan(asin(r / distance)): the apparent radius along the axis
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), clipped to the image

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.centre_world))


@dataclass(frozen=True)
class ProbeLayout:
    """Where the board and its spheres are (world frame, metres)."""

    spheres: tuple[SphereTruth, ...]
    board_centre: np.ndarray  # (3,) centre of the board's top face
    board_x: np.ndarray  # (3,) unit vector along the sphere row (camera's right)
    board_z: np.ndarray  # (3,) unit vector across the board, away from the camera
    board_size_m: tuple[float, float]  # along x, along z
    board_top_y: float

    def sphere(self, kind: str) -> SphereTruth:
        for s in self.spheres:
            if s.kind == kind:
                return s
        raise ProbeRenderError(f"probe layout has no {kind!r} sphere")


def default_probe_camera(width: int = 512, height: int = 384, world_from_camera: np.ndarray | None = None,
                         *, hfov_deg: float = 23.0, yaw_deg: float = 0.0,
                         position=(0.0, 1.2, 0.0)) -> Camera:
    """The probe camera of the virtual rig.

    Parameters
    ----------
    width, height : int
        Image size (pixels).
    world_from_camera : (4, 4) array, optional
        The pose; by default the camera stands at ``position`` and looks ``yaw_deg``
        (clockwise seen from above, 0 = toward −Z) and :data:`PITCH_DEG` down, so the board
        (placed by :func:`probe_layout`) sits in the middle of the frame.
    hfov_deg : float
        Horizontal field of view; 23° frames the default three-sphere board.

    Returns
    -------
    rigs.camera.Camera
    """
    if width < 16 or height < 16:
        raise ProbeRenderError(f"probe camera: size {width}×{height} too small (>= 16×16)")
    if world_from_camera is None:
        yaw, pitch = math.radians(yaw_deg), math.radians(PITCH_DEG)
        fwd = np.array([math.sin(yaw) * math.cos(pitch), -math.sin(pitch), -math.cos(yaw) * math.cos(pitch)])
        eye = np.asarray(position, dtype=np.float64)
        world_from_camera = look_at(eye, eye + fwd, (0.0, 1.0, 0.0))
    M = np.asarray(world_from_camera, dtype=np.float64)
    if M.shape != (4, 4):
        raise ProbeRenderError(f"probe camera: world_from_camera must be 4×4, got {M.shape}")
    return Camera(int(width), int(height), intrinsics(width, height, hfov_deg), M, np.zeros(5))


def _row_pitch(board: ProbeBoard) -> float:
    return max(s.diameter_mm for s in board.spheres) / 1000.0 + SPHERE_GAP_M


def probe_layout(camera: Camera, board: ProbeBoard) -> ProbeLayout:
    """Ground-truth geometry of the board in front of ``camera`` (see the module docstring)."""
    if not board.spheres:
        raise ProbeRenderError("probe board has no spheres")
    R = camera.world_from_camera[:3, :3]
    eye = camera.position
    axis = R[:, 2]
    right = R[:, 0].copy()
    right[1] = 0.0
    if np.linalg.norm(right) < 1e-6:
        raise ProbeRenderError("probe camera: its x axis is vertical; cannot lay the board out")
    right /= np.linalg.norm(right)
    away = np.cross(right, np.array([0.0, 1.0, 0.0]))  # horizontal, away from the camera
    if np.dot(away, axis) < 0:
        away = -away
    mid = eye + PROBE_DISTANCE_M * axis
    n = len(board.spheres)
    pitch = _row_pitch(board)
    radii = [s.radius_m for s in board.spheres]
    bottom = mid[1] - max(radii)
    centres = []
    for i, s in enumerate(board.spheres):
        c = mid + (i - (n - 1) / 2) * pitch * right
        c[1] = bottom + s.radius_m  # every sphere rests on the board
        centres.append(c)
    pix, depth = camera.project(np.array(centres))
    if np.any(depth <= 0):
        raise ProbeRenderError("probe camera: the board is behind the camera")
    truths = []
    for s, c, p in zip(board.spheres, centres, pix):
        dist = float(np.linalg.norm(c - eye))
        if dist <= s.radius_m * 1.5:
            raise ProbeRenderError("probe camera: too close to the spheres")
        ang = math.asin(s.radius_m / dist)
        rpx = camera.fx * math.tan(ang)
        m = int(math.ceil(rpx * 1.15 + 4))
        x0, y0 = max(0, int(p[0]) - m), max(0, int(p[1]) - m)
        x1, y1 = min(camera.width, int(p[0]) + m + 1), min(camera.height, int(p[1]) + m + 1)
        truths.append(SphereTruth(s.kind, c, s.radius_m, np.asarray(p, dtype=np.float64), rpx,
                                  (x0, y0, x1, y1)))
    size_x = (n - 1) * pitch + 2 * max(radii) + 2 * BOARD_MARGIN_M
    board_centre = mid.copy()
    board_centre[1] = bottom
    board_centre = board_centre + away * (BOARD_DEPTH_M / 2 - max(radii) - BOARD_MARGIN_M)
    return ProbeLayout(tuple(truths), board_centre, right, away, (size_x, BOARD_DEPTH_M), float(bottom))


def _rgb(v) -> dict:
    return {"type": "rgb", "value": [float(x) for x in v]}


def _sphere_bsdf(s: Sphere) -> dict:
    if s.kind == "mirror":
        refl = s.reflectance if s.reflectance is not None else (0.52, 0.52, 0.52)
        if s.fresnel is not None:
            return {"type": "conductor", "eta": _rgb(s.fresnel.n), "k": _rgb(s.fresnel.k),
                    "specular_reflectance": _rgb(refl)}
        return {"type": "conductor", "material": "none", "specular_reflectance": _rgb(refl)}
    if s.kind == "black":
        r0 = float(np.mean(s.reflectance)) if s.reflectance is not None else 0.04
        if not 0 < r0 < 0.5:
            raise ProbeRenderError(f"black sphere: reflectance {r0} outside (0, 0.5)")
        ior = (1 + math.sqrt(r0)) / (1 - math.sqrt(r0))
        return {"type": "plastic", "int_ior": ior, "ext_ior": 1.0, "nonlinear": False,
                "diffuse_reflectance": _rgb([BLACK_BASE_ALBEDO] * 3)}
    if s.kind == "diffuse":
        alb = s.albedo if s.albedo is not None else (0.30, 0.31, 0.32)
        return {"type": "diffuse", "reflectance": _rgb(alb)}
    raise ProbeRenderError(f"probe sphere kind {s.kind!r} (expected mirror, black or diffuse)")


def _board_shape(layout: ProbeLayout) -> dict:
    import mitsuba as mi

    sx, sz = layout.board_size_m
    M = np.eye(4)
    # Mitsuba's rectangle spans [-1, 1]² in xy with normal +z; map its normal to +Y
    M[:3, 0] = layout.board_x * sx / 2
    M[:3, 1] = -layout.board_z * sz / 2
    M[:3, 2] = np.cross(layout.board_x, -layout.board_z)
    M[:3, 3] = layout.board_centre
    if M[1, 2] < 0:
        M[:3, 1] *= -1
        M[:3, 2] *= -1
    return {"type": "rectangle", "to_world": mi.ScalarTransform4f(M.tolist()),
            "bsdf": {"type": "diffuse", "reflectance": _rgb(BOARD_ALBEDO)}}


def _crop_sensor(camera: Camera, bbox, spp: int, seed: int) -> dict:
    from solve.scene import sensor_dict

    d = sensor_dict(camera, spp=spp, seed=seed, rfilter="gaussian")
    x0, y0, x1, y1 = bbox
    d["film"].update({"crop_offset_x": int(x0), "crop_offset_y": int(y0),
                      "crop_width": int(x1 - x0), "crop_height": int(y1 - y0)})
    return d


def probe_scene_dict(env, sun: Sun | None, *, camera: Camera, board: ProbeBoard, spp: int = 64,
                     seed: int = 0, sphere_spp: int | None = None,
                     max_depth: int = 8) -> tuple[dict, ProbeLayout, list]:
    """The Mitsuba scene of the probe view: sensor 0 the full frame (Gaussian pixel filter,
    like a lens PSF), then one crop sensor per sphere (the sun's sub-pixel images in the
    mirror and the black sphere, and the diffuse shading, need many samples).

    Returns
    -------
    scene : dict, layout : ProbeLayout, crops : list of (sensor index, bbox)
    """
    from solve.scene import envmap_dict, sensor_dict, sun_disk_dict

    layout = probe_layout(camera, board)
    d: dict = {"type": "scene",
               "integrator": {"type": "path", "max_depth": int(max_depth), "hide_emitters": False}}
    d["sensor_000"] = sensor_dict(camera, spp=spp, seed=seed, rfilter="gaussian")
    crops = []
    sspp = int(sphere_spp if sphere_spp is not None else 4 * spp)
    for s in layout.spheres:
        if sspp > 0:
            k = len(crops) + 1
            d[f"sensor_{k:03d}"] = _crop_sensor(camera, s.bbox, sspp, seed + 17 * k)
            crops.append((k, s.bbox))
    for i, (s, t) in enumerate(zip(board.spheres, layout.spheres)):
        d[f"sphere_{i}_{s.kind}"] = {"type": "sphere", "center": [float(x) for x in t.centre_world],
                                     "radius": float(t.radius_m), "bsdf": _sphere_bsdf(s)}
    d["board"] = _board_shape(layout)
    if env is not None:
        d["env"] = envmap_dict(env)
    if sun is not None and max(sun.irradiance) > 0:
        import mitsuba as mi

        d["sun"] = sun_disk_dict(sun)
        # the disk is 10 km from the world origin; the board, ~20 m from it, would see it 0.1°
        # off ``to_sun`` (parallax) — the real sun has none: centre the disk on the board
        d["sun"]["to_world"] = (mi.ScalarTransform4f().translate([float(v) for v in layout.board_centre])
                                @ d["sun"]["to_world"])
    if "env" not in d and "sun" not in d:
        raise ProbeRenderError("probe render: no light (env and sun both missing)")
    return d, layout, crops


def render_probe(env, sun: Sun | None, *, camera: Camera, board: ProbeBoard, spp: int = 64, seed: int = 0,
                 sphere_spp: int | None = None, max_depth: int = 8) -> np.ndarray:
    """Render the probe camera's view of the board under ``env`` + ``sun``.

    Parameters
    ----------
    env : (H, W, 3) float32 array or EXR path
        Sky env map, Mitsuba envmap convention, sun removed.
    sun : rigs.lighting.Sun or None
        Rendered as a real 0.53° disk (seen in the mirror and the black sphere).
    camera : rigs.camera.Camera
        The probe camera (e.g. :func:`default_probe_camera`); distortion is not rendered.
    board : rigs.model.ProbeBoard
        The rig's probe board (kinds, diameters, reflectances, albedo, Fresnel).
    spp : int
        Samples per pixel of the whole frame (rendered in passes of ≤ 6 M samples).
    seed : int
    sphere_spp : int, optional
        Samples per pixel of each sphere's crop (default 4 × spp): the sun's sub-pixel
        images in the mirror and black spheres and the diffuse sphere's shading (what the
        sun's intensity is measured on) need them.

    Returns
    -------
    (H, W, 3) float32, scene radiance (HDR units).

    Raises
    ------
    ProbeRenderError, solve.scene.SceneError
    """
    from solve.scene import load_scene

    if not isinstance(spp, int) or spp < 1:
        raise ProbeRenderError(f"probe render: spp must be a positive integer, got {spp!r}")
    if isinstance(env, (str, os.PathLike)):
        from calibrate.exr import read_exr

        env, _ = read_exr(env)
    d, layout, crops = probe_scene_dict(env, sun, camera=camera, board=board, spp=spp, seed=seed,
                                        sphere_spp=sphere_spp, max_depth=max_depth)
    scene = load_scene(d)
    img = _render_passes(scene, 0, camera.width * camera.height, spp, seed)
    sspp = int(sphere_spp if sphere_spp is not None else 4 * spp)
    for k, (x0, y0, x1, y1) in crops:
        crop = _render_passes(scene, k, (x1 - x0) * (y1 - y0), sspp, seed + 1000 * k)
        # the crop saw spp + sspp samples in total once merged with the full frame's
        img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * spp + crop * sspp) / (spp + sspp)
    return img.astype(np.float32)


def _render_passes(scene, sensor: int, lanes: int, spp: int, seed: int) -> np.ndarray:
    """Render in passes of at most PASS_SAMPLES samples (mi.render holds W·H·spp lanes at
    once); the per-pass count is a perfect square, which multijitter factors exactly."""
    from solve.scene import render

    per = max(1, min(spp, PASS_SAMPLES // max(lanes, 1)))
    per = int(math.isqrt(per)) ** 2
    passes = max(1, math.ceil(spp / per))
    return render(scene, sensor=sensor, spp=per, seed=seed, passes=passes).astype(np.float64)
