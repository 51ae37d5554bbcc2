"""The geometry pass: cast a photo camera's sub-pixel rays into the mesh (independent of ρ).

Each photo pixel is sampled by S×S sub-pixel rays: we render Mitsuba's ``aov`` integrator
(uv, geometric normal, position) with the photo's own sensor at S× the resolution and one
sample per sub-pixel (``camera.scaled(S)`` keeps the image plane, so sub-pixel (i', j') lies
inside photo pixel (i' // S, j' // S)). The rays are exactly the ones the renderer traces for
that photo, so the pixel → texel map and the rendered image R are registered by
construction. The same render evaluates the sun's visibility: a nested ``direct`` integrator
on a white (albedo 1) copy of the mesh lit only by a unit ``directional`` sun returns
cosθ·V/π, so V = 1 where it is positive (shadow rays toward the sun, cast inside Mitsuba).
Rendering instead of calling ``scene.ray_intersect`` keeps one code path for ``scalar_rgb``
(where a Python loop over rays would be needed) and the JIT variants.

Mitsuba's camera rays start on the near-clip plane, so the hit *distance* is computed from
the position, not from ``si.t``; back-facing hits (n·d ≥ 0) are dropped (docs/conventions.md,
"Mitsuba 3.9").

**Tiles** (issue 19: 24-MP photos). The pass over a big photo is cut into image tiles
(:func:`photo_tiles`): :func:`geometry_scene` loads the mesh once per photo, and each tile is
one render of a *tile camera* (:func:`tile_camera`, :func:`tile_sensor_dict`: the photo's
camera with its principal point moved to the tile, a film of the tile's size), so the rays
are the same rays as in the whole-photo pass and memory is bounded by the tile (≈ 50 bytes
per sub-ray while a tile is in flight). A film crop window would cast the same rays, but
Mitsuba bakes the crop offset into the kernel as a literal and compiles one kernel per tile
(1–5 s each); the principal point and the pose are opaque kernel inputs, so all tiles of one
size share one kernel: :func:`photo_tiles` cuts equal tiles and :func:`render_window` gives
every tile of a photo the same render size. :func:`padded_window` grows a tile by a halo so
that the boundary falloffs of :mod:`solve.weights`, which look a few pixels around each ray,
are the same at tile seams.

Public objects
--------------
- :class:`RayHits`, :func:`cast_photo_rays`, :func:`grid_neighbours`
- :func:`geometry_scene`, :func:`photo_tiles`, :func:`padded_window`, :func:`render_window`,
  :func:`bucketed_window`
- :func:`tile_camera`, :func:`tile_sensor_dict` (one kernel per tile size), :func:`crop_sensor_dict`
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigs.camera import Camera
from rigs.lighting import Sun
from solve import scene as msc


@dataclass(frozen=True)
class RayHits:
    """Sub-pixel ray hits of one photo, on the (H·S, W·S) sub-pixel grid.

    Attributes
    ----------
    camera : the photo's camera (photo resolution)
    rays_per_axis : S
    front : (H·S, W·S) bool — the ray hit a front face
    uv : (H·S, W·S, 2) float32 internal uv (``si.uv``)
    normal : (H·S, W·S, 3) float32 geometric normal (world)
    position : (H·S, W·S, 3) float32 hit point (world, metres)
    distance : (H·S, W·S) float32 distance from the camera centre (metres; inf on misses)
    cos_view : (H·S, W·S) float32 cosine between the normal and the direction to the camera
    sun_lit : (H·S, W·S) bool or None — the sun reaches the hit point (None: no sun)
    seconds : float — time of the pass
    origin : (x0, y0) photo pixel of the grid's first row and column (a tile's window; (0, 0)
        for the whole photo); the grid then covers ``front.shape / S`` photo pixels from there
    sun_direct : (H·S, W·S) float32 or None — cosθ·V/π of the sun at the hit (shading normal,
        per unit sun irradiance: the direct sun term of an albedo-1 diffuse surface; None: no sun)
    """

    camera: Camera
    rays_per_axis: int
    front: np.ndarray
    uv: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    distance: np.ndarray
    cos_view: np.ndarray
    sun_lit: np.ndarray | None
    seconds: float
    origin: tuple[int, int] = (0, 0)
    sun_direct: np.ndarray | None = None

    @property
    def pixel_index(self) -> np.ndarray:
        """(H·S, W·S) int64 flat index of the (whole) photo's pixel each sub-ray belongs to."""
        S = self.rays_per_axis
        hs, ws = self.front.shape
        x0, y0 = self.origin
        ii, jj = np.meshgrid(np.arange(hs) // S + y0, np.arange(ws) // S + x0, indexing="ij")
        return (ii * self.camera.width + jj).astype(np.int64)

    def crop(self, x0: int, y0: int, w: int, h: int) -> "RayHits":
        """The rays of photo pixels [x0, x0+w) × [y0, y0+h) (inside this grid's window)."""
        S = self.rays_per_axis
        ox, oy = self.origin
        r = slice((y0 - oy) * S, (y0 - oy + h) * S)
        c = slice((x0 - ox) * S, (x0 - ox + w) * S)
        return RayHits(self.camera, S, self.front[r, c], self.uv[r, c], self.normal[r, c],
                       self.position[r, c], self.distance[r, c], self.cos_view[r, c],
                       None if self.sun_lit is None else self.sun_lit[r, c], self.seconds, (x0, y0),
                       None if self.sun_direct is None else self.sun_direct[r, c])


Window = tuple[int, int, int, int]  # (x0, y0, width, height) in photo pixels


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` near-equal (start, length) spans of [0, n) (lengths differ by at most 1)."""
    q, r = divmod(n, parts)
    out, a = [], 0
    for i in range(parts):
        ln = q + (1 if i < r else 0)
        out.append((a, ln))
        a += ln
    return out


def photo_tiles(width: int, height: int, tile: int | None) -> list[Window]:
    """Cut a ``width`` × ``height`` photo into tiles of at most ``tile`` × ``tile`` pixels,
    row-major (None or a tile ≥ the photo: one window, the whole photo). The tiles of a row
    (column) are as equal as the photo allows — their sizes differ by at most one pixel — so
    that every tile renders through one compiled kernel (:func:`tile_sensor_dict`)."""
    if tile is None or (tile >= width and tile >= height):
        return [(0, 0, int(width), int(height))]
    t = int(tile)
    if t < 1:
        raise msc.SceneError(f"tile must be a positive number of pixels, got {tile!r}")
    xs = _split(int(width), -(-int(width) // t))
    ys = _split(int(height), -(-int(height) // t))
    return [(x, y, w, h) for y, h in ys for x, w in xs]


def padded_window(window: Window, halo: int, width: int, height: int) -> Window:
    """``window`` grown by ``halo`` pixels on every side, clipped to the photo."""
    x0, y0, w, h = window
    a, b = max(0, x0 - halo), max(0, y0 - halo)
    return a, b, min(width, x0 + w + halo) - a, min(height, y0 + h + halo) - b


def render_window(window: Window, size: tuple[int, int], width: int, height: int) -> Window:
    """A window of ``size`` (w, h) that contains ``window``, moved to lie inside the
    ``width`` × ``height`` photo where it fits (an axis longer than the photo is the photo's).
    Rendering every tile of a photo through one such size lets them share one kernel."""
    x0, y0, w, h = (int(v) for v in window)
    uw, uh = min(int(size[0]), int(width)), min(int(size[1]), int(height))
    if uw < w or uh < h:
        raise msc.SceneError(f"render size {size} is smaller than the tile {window}")
    # from the tile's corner, moved back where it would run off the photo
    return max(min(x0, width - uw), 0), max(min(y0, height - uh), 0), uw, uh


def bucketed_window(window: Window, width: int, height: int, multiple: int = 64) -> Window:
    """:func:`render_window` of ``window`` grown to the next multiple of ``multiple`` pixels a
    side: crops of assorted sizes (the voxel solve's per-cell, per-photo footprints) then fall
    into few sizes, so that they share few compiled kernels (:func:`tile_sensor_dict`)."""
    m = max(1, int(multiple))
    w, h = int(window[2]), int(window[3])
    return render_window(window, (-(-w // m) * m, -(-h // m) * m), width, height)


def tile_camera(camera: Camera, window: Window) -> Camera:
    """The pinhole camera whose image is ``window`` (x0, y0, w, h) of ``camera``'s image:
    the same pose and focal length, the principal point moved by (−x0, −y0), a w × h image.
    Its pixel (i, j) is the photo's pixel (y0 + i, x0 + j), ray for ray; the window may reach
    beyond the photo (those pixels are rays outside the photo's field of view)."""
    x0, y0, w, h = (int(v) for v in window)
    if w < 1 or h < 1:
        raise msc.SceneError(f"tile {window} has no pixels")
    K = np.array(camera.K, dtype=np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(w, h, K, np.array(camera.world_from_camera, dtype=np.float64), np.array(camera.dist))


def tile_sensor_dict(camera: Camera, window: Window | None, *, spp: int, seed: int,
                     sampler: str = "multijitter") -> dict:
    """A Mitsuba sensor dict that renders only ``window`` (x0, y0, w, h) of ``camera``'s photo,
    for one compiled kernel per tile *size* (issue 19).

    It is :func:`solve.scene.sensor_dict` of :func:`tile_camera`: the window's place is in the
    principal point offset and the pose, which Mitsuba keeps as opaque (non-literal) kernel
    inputs, where an ``hdrfilm`` crop window (``crop_offset_x/y``) is a literal that makes
    Mitsuba compile a new kernel for every tile. Two such sensors of the same size — tiles of
    one photo, or crops of different photos — reuse one kernel of the same scene (Dr.Jit's
    kernel cache; tests/test_solve_tiles.py checks it with ``dr.kernel_history``). The rays
    are the crop window's rays. None or the whole photo: the photo's own sensor."""
    if window is None or (int(window[2]), int(window[3]), int(window[0]), int(window[1])) == \
            (camera.width, camera.height, 0, 0):
        return msc.sensor_dict(camera, spp=spp, seed=seed, sampler=sampler)
    return msc.sensor_dict(tile_camera(camera, window), spp=spp, seed=seed, sampler=sampler)


def crop_sensor_dict(camera: Camera, window: Window | None, *, spp: int, seed: int,
                     sampler: str = "multijitter") -> dict:
    """:func:`tile_sensor_dict` of a ``window`` that must lie inside the photo."""
    if window is not None and (window[2], window[3]) != (camera.width, camera.height):
        x0, y0, w, h = (int(v) for v in window)
        if not (0 <= x0 and 0 <= y0 and w >= 1 and h >= 1 and x0 + w <= camera.width
                and y0 + h <= camera.height):
            raise msc.SceneError(f"tile {window} does not lie inside the {camera.width}×{camera.height} photo")
    return tile_sensor_dict(camera, window, spp=spp, seed=seed, sampler=sampler)


def grid_neighbours() -> tuple[tuple[tuple[slice, slice], tuple[slice, slice]], ...]:
    """Index pairs (a, b) of the sub-ray grid: ``x[a]`` and ``x[b]`` are each ray and its
    neighbour below (axis 0), then to the right (axis 1)."""
    return (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
            ((slice(None), slice(None, -1)), (slice(None), slice(1, None))))


_AOVS = "uv:uv,nn:geo_normal,pp:position,dd:depth"


def geometry_scene(mesh_path: str | Path, camera: Camera, sun: Sun | None, *,
                   rays_per_axis: int = 2, seed: int = 0):
    """The Mitsuba scene of a photo's geometry pass (the mesh loaded once, reused by every
    tile): an ``aov`` integrator (uv, normal, position, depth) with, under a sun, a nested
    ``direct`` integrator on a white mesh lit by a unit sun (its sun visibility); sensor 0 is
    the photo's camera at S× resolution with one independent sample per sub-pixel."""
    S = int(rays_per_axis)
    if S < 1:
        raise msc.SceneError(f"rays_per_axis must be >= 1, got {rays_per_axis!r}")
    cam = camera.scaled(S) if S > 1 else camera
    integrator: dict = {"type": "aov", "aovs": _AOVS}
    has_sun = sun is not None and max(sun.irradiance) > 0
    shapes = {"mesh": msc.mesh_dict(mesh_path, albedo=1.0)}
    if has_sun:
        assert sun is not None
        integrator["sunvis"] = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
        unit = Sun(sun.to_sun, (1.0, 1.0, 1.0), sun.angular_diameter_deg)
        d = msc.scene_dict(shapes=shapes, cameras=[cam], sun=unit, integrator=integrator, spp=1,
                           seed=seed)
    else:
        # scene_dict insists on a light; an AOV-only pass needs none, so assemble the dict
        # from the same validated pieces
        d = {"type": "scene", "integrator": integrator, "mesh": shapes["mesh"]}
        d["sensor_000"] = msc.sensor_dict(cam, spp=1, seed=seed)
    d["sensor_000"]["sampler"] = {"type": "independent", "sample_count": 1, "seed": int(seed)}
    return msc.load_scene(d)


def cast_photo_rays(mesh_path: str | Path, camera: Camera, sun: Sun | None, *,
                    rays_per_axis: int = 2, seed: int = 0, window: Window | None = None,
                    scene=None) -> RayHits:
    """Cast S×S rays per pixel of ``camera`` into the mesh; optionally test the sun.

    Parameters
    ----------
    mesh_path : the PLY/OBJ mesh (world frame)
    camera : the photo camera (OpenCV convention)
    sun : the photo's sun, or None (overcast: no shadow boundaries)
    rays_per_axis : S (S² rays per pixel, each jittered inside its sub-pixel)
    seed : sampler seed of the jitter
    window : (x0, y0, w, h) photo pixels: cast only this tile's rays (None: the whole photo)
    scene : a :func:`geometry_scene` of the same mesh, camera, sun and S (None: built here)

    Returns
    -------
    RayHits (``origin`` = the window's corner)
    """
    t0 = time.perf_counter()
    mi = msc._mi()
    S = int(rays_per_axis)
    if S < 1:
        raise msc.SceneError(f"rays_per_axis must be >= 1, got {rays_per_axis!r}")
    has_sun = sun is not None and max(sun.irradiance) > 0
    sc = scene if scene is not None else geometry_scene(mesh_path, camera, sun, rays_per_axis=S,
                                                        seed=seed)
    whole = window is None or (window[2], window[3]) == (camera.width, camera.height)
    if whole:
        img = np.array(mi.render(sc, sensor=0, spp=1, seed=int(seed)), dtype=np.float32)
        origin = (0, 0)
    else:
        assert window is not None
        cam = camera.scaled(S) if S > 1 else camera
        x0, y0, w, h = window
        sd = tile_sensor_dict(cam, (x0 * S, y0 * S, w * S, h * S), spp=1, seed=seed)
        sd["sampler"] = {"type": "independent", "sample_count": 1, "seed": int(seed)}
        sensor = mi.load_dict(sd)
        img = np.array(mi.render(sc, sensor=sensor, spp=1, seed=int(seed)), dtype=np.float32)
        origin = (int(x0), int(y0))
    off = 3 if has_sun else 0
    if img.shape[2] != off + 9:
        raise msc.SceneError(f"unexpected AOV layout: {img.shape[2]} channels")
    uv = img[..., off:off + 2]
    n = img[..., off + 2:off + 5]
    p = img[..., off + 5:off + 8]
    depth = img[..., off + 8]
    centre = camera.position.astype(np.float32)
    v = p - centre
    dist = np.sqrt(np.einsum("...k,...k->...", v, v))
    hit = depth > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        cosv = -np.einsum("...k,...k->...", n, v)
        cosv /= dist
    del v
    front = hit & (cosv > 1e-6) & np.isfinite(cosv)
    dist = np.where(hit, dist, np.inf).astype(np.float32)
    cosv = np.where(front, cosv, 0).astype(np.float32)
    lit = direct = None
    if has_sun:
        lit = front & (img[..., 0] + img[..., 1] + img[..., 2] > 1e-7)
        direct = np.where(lit, img[..., :3].mean(axis=-1), 0.0).astype(np.float32)
    # views, not copies of the AOV film: one buffer per tile
    return RayHits(camera, S, front, uv, n, p, dist, cosv, lit, time.perf_counter() - t0, origin, direct)


def back_face_share(hits: "list[RayHits]") -> tuple[float, int]:
    """The fraction of the photos' ray hits that are back faces, and the number of hits: most
    hits on back faces means the mesh's faces are wound inward (normals pointing in)."""
    n_hit = sum(int(np.isfinite(h.distance).sum()) for h in hits)
    n_back = sum(int((np.isfinite(h.distance) & ~h.front).sum()) for h in hits)
    return (n_back / n_hit if n_hit else 0.0), n_hit


def back_face_message(share: float) -> str:
    """The one line that says so (issue 15: a silent trap made loud)."""
    return (f"{100 * share:.0f} % of hits were back faces — check the normals (the mesh's faces "
            "may be wound inward: flip them)")
