"""The OpenCV → Mitsuba camera conversion (docs/conventions.md "Cameras", "Mitsuba 3.9").

A known 3D point must land on the pixel the OpenCV projection (rigs.camera.Camera.project)
predicts, to a small fraction of a pixel, with the principal point off-centre and a
non-square image: checked on the sensor's rays, on a rendered emissive sphere, and on the
solver's geometry pass (every sub-pixel ray's hit projects back into its own sub-pixel).
"""

from __future__ import annotations

import numpy as np
import pytest

from rigs.camera import Camera, look_at


def _camera(width=96, height=64, f=80.0, cx=31.3, cy=40.7, eye=(0.4, 1.1, 3.2), target=(0.1, 0.6, 0.0)):
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return Camera(width, height, K, look_at(eye, target))


def _points(cam: Camera, rng, n=24):
    """World points in front of the camera spread over the image (margin 3 px)."""
    u = rng.uniform(3, cam.width - 4, n)
    v = rng.uniform(3, cam.height - 4, n)
    z = rng.uniform(1.0, 6.0, n)
    x = (u - cam.cx) / cam.fx * z
    y = (v - cam.cy) / cam.fy * z
    pc = np.stack([x, y, z, np.ones(n)], axis=1)
    return (pc @ cam.world_from_camera.T)[:, :3]


def test_sensor_rays_pass_through_projected_points(mitsuba_variant, rng):
    import mitsuba as mi

    from solve.scene import sensor_dict

    cam = _camera()
    sensor = mi.load_dict(sensor_dict(cam, spp=1))
    pts = _points(cam, rng)
    px, depth = cam.project(pts)
    assert np.all(depth > 0)
    for (u, v), p in zip(px, pts):
        # Mitsuba's film position sample: pixel j spans [j, j+1] → OpenCV u ↦ (u + 0.5) / W
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float((u + 0.5) / cam.width), float((v + 0.5) / cam.height)),
                                   mi.Point2f(0.5, 0.5))
        o = np.array(ray.o, dtype=np.float64).ravel()
        d = np.array(ray.d, dtype=np.float64).ravel()
        d /= np.linalg.norm(d)
        off = (p - o) - np.dot(p - o, d) * d
        miss_px = np.linalg.norm(off) / np.dot(p - cam.position, d) * cam.fx
        assert miss_px < 2e-3, f"ray for pixel ({u:.2f}, {v:.2f}) misses its point by {miss_px:.4f} px"


@pytest.mark.parametrize("centre_px", [(20.3, 17.8), (70.6, 45.2)])
def test_rendered_sphere_centroid_matches_opencv_projection(mitsuba_variant, centre_px):
    from solve.scene import load_scene, render, sensor_dict

    cam = _camera()
    u, v = centre_px
    z = 3.0
    centre = (cam.world_from_camera @ np.array([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z, 1]))[:3]
    radius = 2.5 / cam.fx * z  # ≈ 2.5 px
    d = {"type": "scene", "integrator": {"type": "direct"},
         "sensor": sensor_dict(cam, spp=256),
         "ball": {"type": "sphere", "center": [float(c) for c in centre], "radius": float(radius),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}}
    img = render(load_scene(d), spp=256)[..., 1].astype(np.float64)
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    m = img.sum()
    cu, cv = (img * jj).sum() / m, (img * ii).sum() / m
    px, _ = cam.project(centre[None])
    pu, pv = px[0]
    assert abs(pu - u) < 1e-6 and abs(pv - v) < 1e-6
    assert abs(cu - pu) < 0.05 and abs(cv - pv) < 0.05, (cu, cv, pu, pv)
    # the sphere (≈ 2.5 px radius, a little more off-axis) is all there, not clipped
    assert np.pi * 2.5 ** 2 < m < 1.3 * np.pi * 2.5 ** 2


def test_geometry_pass_hits_project_into_their_subpixel(mitsuba_variant, tmp_path):
    from test_solve_support import build_corner

    from solve.raycast import cast_photo_rays

    corner = build_corner(tmp_path)
    cam = _camera(width=40, height=30, f=34.0, cx=23.4, cy=12.1, eye=(3.4, 1.9, 3.6),
                  target=(0.7, 0.35, 0.7))
    S = 3
    hits = cast_photo_rays(corner.mesh_path, cam, None, rays_per_axis=S, seed=3)
    assert hits.front.mean() > 0.3
    ii, jj = np.nonzero(hits.front)
    (px, _) = cam.project(hits.position[ii, jj].astype(np.float64))
    # sub-pixel (i', j') spans OpenCV [j'/S − ½, (j'+1)/S − ½) (pixel centres at integers)
    lo_u, lo_v = jj / S - 0.5, ii / S - 0.5
    tol = 2e-3
    assert np.all(px[:, 0] >= lo_u - tol) and np.all(px[:, 0] <= lo_u + 1 / S + tol)
    assert np.all(px[:, 1] >= lo_v - tol) and np.all(px[:, 1] <= lo_v + 1 / S + tol)
    # distances are measured from the camera centre, not from the near-clip plane
    dist = np.linalg.norm(hits.position[ii, jj] - cam.position, axis=1)
    np.testing.assert_allclose(hits.distance[ii, jj], dist, rtol=1e-5)
    assert np.all((hits.cos_view[ii, jj] > 0) & (hits.cos_view[ii, jj] <= 1 + 1e-6))
