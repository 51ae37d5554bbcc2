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

Public objects
--------------
- :class:`RayHits`, :func:`cast_photo_rays`, :func:`grid_neighbours`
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

    @property
    def pixel_index(self) -> np.ndarray:
        """(H·S, W·S) int64 flat index of the photo pixel each sub-ray belongs to."""
        S = self.rays_per_axis
        hs, ws = self.front.shape
        ii, jj = np.meshgrid(np.arange(hs) // S, np.arange(ws) // S, indexing="ij")
        return (ii * self.camera.width + jj).astype(np.int64)


def grid_neighbours() -> tuple[tuple[tuple[slice, slice], tuple[slice, slice]], ...]:
    """Index pairs (a, b) of the sub-ray grid: ``x[a]`` and ``x[b]`` are each ray and its
    neighbour below (axis 0), then to the right (axis 1)."""
    return (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
            ((slice(None), slice(None, -1)), (slice(None), slice(1, None))))


def cast_photo_rays(mesh_path: str | Path, camera: Camera, sun: Sun | None, *,
                    rays_per_axis: int = 2, seed: int = 0) -> RayHits:
    """Cast S×S rays per pixel of ``camera`` into the mesh; optionally test the sun.

    Parameters
    ----------
    mesh_path : the PLY/OBJ mesh (world frame)
    camera : the photo camera (OpenCV convention)
    sun : the photo's sun, or None (overcast: no shadow boundaries)
    rays_per_axis : S (S² rays per pixel, each jittered inside its sub-pixel)
    seed : sampler seed of the jitter

    Returns
    -------
    RayHits
    """
    t0 = time.perf_counter()
    mi = msc._mi()
    S = int(rays_per_axis)
    if S < 1:
        raise msc.SceneError(f"rays_per_axis must be >= 1, got {rays_per_axis!r}")
    cam = camera.scaled(S) if S > 1 else camera
    aovs = "uv:uv,nn:geo_normal,pp:position,dd:depth"
    integrator: dict = {"type": "aov", "aovs": aovs}
    has_sun = sun is not None and max(sun.irradiance) > 0
    shapes = {"mesh": msc.mesh_dict(mesh_path, albedo=1.0)}
    if has_sun:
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
    sc = msc.load_scene(d)
    img = np.array(mi.render(sc, sensor=0, spp=1, seed=int(seed)), dtype=np.float32)
    off = 3 if has_sun else 0
    if img.shape[2] != off + 9:
        raise msc.SceneError(f"unexpected AOV layout: {img.shape[2]} channels")
    uv = img[..., off:off + 2]
    n = img[..., off + 2:off + 5]
    p = img[..., off + 5:off + 8]
    depth = img[..., off + 8]
    centre = camera.position.astype(np.float32)
    v = p - centre
    dist = np.linalg.norm(v, axis=-1)
    hit = depth > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        d_unit = v / dist[..., None]
        cosv = -np.sum(n * d_unit, axis=-1)
    front = hit & (cosv > 1e-6) & np.isfinite(cosv)
    dist = np.where(hit, dist, np.inf).astype(np.float32)
    cosv = np.where(front, cosv, 0).astype(np.float32)
    lit = None
    if has_sun:
        lit = front & (img[..., 0] + img[..., 1] + img[..., 2] > 1e-7)
    return RayHits(camera, S, front, uv, n, p, dist, cosv, lit, time.perf_counter() - t0)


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
