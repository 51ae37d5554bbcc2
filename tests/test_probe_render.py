"""sim/probe.py: the probe board's layout and the physics of its render.

Under a uniform sky of radiance L (no sun): the mirror shows 0.52 L wherever it reflects
the sky; the top of the diffuse sphere (normal up, sees only the sky) shows albedo × L; the
black sphere's centre shows its 4 % coating reflection plus its near-black base.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rigs.model import load_rig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rig():
    return load_rig(ROOT / "rigs" / "virtual.toml")


def test_layout_projects_spheres_left_to_right(rig):
    from sim.probe import default_probe_camera, probe_layout

    cam = default_probe_camera(512, 384)
    lay = probe_layout(cam, rig.probe)
    assert [s.kind for s in lay.spheres] == ["mirror", "black", "diffuse"]
    xs = [s.centre_px[0] for s in lay.spheres]
    assert xs == sorted(xs) and 0 < xs[0] and xs[-1] < 512
    for s in lay.spheres:
        px, depth = cam.project(s.centre_world[None])
        assert np.allclose(px[0], s.centre_px) and depth[0] > 0
        # resting on the board, which is horizontal (+Y up)
        assert s.centre_world[1] - s.radius_m == pytest.approx(lay.board_top_y)
        assert 40 < s.radius_px < 70
    # the board follows the camera pose (a yawed camera sees the same picture)
    cam2 = default_probe_camera(512, 384, yaw_deg=130.0)
    lay2 = probe_layout(cam2, rig.probe)
    assert np.allclose([s.centre_px for s in lay2.spheres], [s.centre_px for s in lay.spheres], atol=1e-6)


def test_uniform_sky_physics(rig, mitsuba_variant):
    from sim.probe import default_probe_camera, probe_layout, render_probe

    cam = default_probe_camera(160, 120)
    env = np.full((32, 64, 3), 1000.0, np.float32)
    img = render_probe(env, None, camera=cam, board=rig.probe, spp=16, sphere_spp=144, seed=1)
    assert img.shape == (120, 160, 3) and img.dtype == np.float32
    lay = probe_layout(cam, rig.probe)
    m, b, d = (lay.sphere(k) for k in ("mirror", "black", "diffuse"))
    # mirror: upper part reflects the sky
    top = img[int(m.centre_px[1] - 0.6 * m.radius_px), int(round(m.centre_px[0]))]
    assert np.allclose(top, 520.0, rtol=0.01)
    # diffuse: the pixel whose normal points up sees the sky only
    px_top = cam.project((d.centre_world + d.radius_m * np.array([0, 1.0, 0]))[None])[0][0]
    val = img[int(round(px_top[1])) + 1, int(round(px_top[0]))]
    assert np.allclose(val / 1000.0, [0.30, 0.31, 0.32], rtol=0.04)
    # black: ~4 % Fresnel + the base's diffuse share, far darker than the others
    cb = img[int(round(b.centre_px[1])) - 3:int(round(b.centre_px[1])) + 4,
             int(round(b.centre_px[0])) - 3:int(round(b.centre_px[0])) + 4].mean(axis=(0, 1))
    assert np.all((cb > 35) & (cb < 60))


def test_sun_is_seen_in_mirror_and_black_sphere(rig, mitsuba_variant):
    from rigs.lighting import Sun
    from sim.probe import default_probe_camera, probe_layout, render_probe

    cam = default_probe_camera(160, 120)
    env = np.full((32, 64, 3), 100.0, np.float32)
    sun = Sun((-0.5, 0.7, 0.3), (1.0e6, 1.0e6, 1.0e6))
    img = render_probe(env, sun, camera=cam, board=rig.probe, spp=4, sphere_spp=256, seed=2)
    lay = probe_layout(cam, rig.probe)
    for kind in ("mirror", "black"):
        x0, y0, x1, y1 = lay.sphere(kind).bbox
        assert img[y0:y1, x0:x1].max() > 1000 * 100  # the disk, far above the sky


def test_bad_inputs(rig):
    from sim.probe import ProbeRenderError, default_probe_camera, render_probe

    with pytest.raises(ProbeRenderError, match="too small"):
        default_probe_camera(8, 8)
    cam = default_probe_camera(64, 48)
    with pytest.raises(ProbeRenderError, match="spp"):
        render_probe(np.ones((8, 16, 3), np.float32), None, camera=cam, board=rig.probe, spp=0)
