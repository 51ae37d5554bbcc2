"""The virtual temple photographed for photogrammetry (sim.sfm_views), and SfM against its truth.

Fast: the views themselves (8-bit sRGB photos, true cameras on a ring looking at the temple).
Slow: ``scene poses`` on 24 views at 1152×768, matched in walking order (sequential, 12
neighbours), aligned to the true cameras by a similarity. The procedural temple is
mirror-symmetric front/back and its two long sides alike: at 480×360 with exhaustive matching
SIFT matched views with the ones opposite and the mapper folded 9 of 24 onto the other side
(30 views on two rings at 480×360 fold too; the benchmark's 30 views at 3000×2000 did not). Real temples are
not this symmetric once weathered, and field photos include their surroundings; docs/poses.md
says what to do.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("mitsuba")
cv2 = pytest.importorskip("cv2")


def test_sfm_views_are_ldr_photos_on_a_ring(tmp_path):
    from sim.sfm_views import RINGS, ring_cameras, render_sfm_views
    from sim.world import VirtualWorld

    world = VirtualWorld("test", views=1, lightings=("sunny-morning",), cache_dir=tmp_path / "cache")
    truth = render_sfm_views(world, 4, width=64, height=48, out_dir=tmp_path / "views", spp=1)
    assert sorted(truth) == [f"sfm_{i:03d}" for i in range(4)]
    for stem, cam in truth.items():
        img = cv2.imread(str(tmp_path / "views" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert img.std() > 5  # the temple, not a blank frame
        # on the ring, looking at the temple's target point (it projects near the image centre)
        radius, height, target = RINGS[0]
        c = cam.position
        assert math.hypot(c[0], c[2]) == pytest.approx(radius) and c[1] == pytest.approx(height)
        uv, z = cam.project(np.array([target]))
        assert z[0] > 0 and np.abs(uv[0] - [31.5, 23.5]).max() < 1e-6
    # azimuth steps are even: 24 views are 15° apart, 30 views sit on two rings
    az = sorted(math.degrees(math.atan2(c.position[0], -c.position[2])) % 360 for c in ring_cameras(24, 64, 48))
    assert np.allclose(np.diff(az), 15.0)
    assert len({round(c.position[1], 3) for c in ring_cameras(30, 64, 48)}) == 2


@pytest.mark.slow
def test_sfm_on_virtual_views_matches_truth(tmp_path):
    # the temple is mirror-symmetric: at 480×360 with exhaustive matching SfM folded 9 of 24
    # views onto the opposite side; at 1152×768, matched in walking order (sequential, the
    # 12 neighbours), the ring comes out whole (what `unlight demo --poses sfm` does)
    from scene.poses import read_poses
    from scene.similarity import umeyama
    from sim.sfm_views import render_sfm_views
    from sim.world import VirtualWorld
    from unlight_cli import main

    world = VirtualWorld("default", views=1, lightings=("sunny-morning",))
    truth = render_sfm_views(world, 24, width=1152, height=768, out_dir=tmp_path / "views", spp=4)
    cam = tmp_path / "camera.json"
    cam.write_text(__import__("json").dumps(next(iter(truth.values())).to_dict()))
    photos = sorted(str(p) for p in (tmp_path / "views").glob("*.png"))
    assert main(["scene", "poses", *photos, "--camera", str(cam), "--matcher", "sequential", "--overlap", "12",
                 "-o", str(tmp_path / "poses")]) == 0
    got = read_poses(tmp_path / "poses")
    assert len(got) >= 0.9 * len(truth)
    st = sorted(got)
    A = np.array([got[s].position for s in st])
    B = np.array([truth[s].position for s in st])
    S = umeyama(A, B)
    diam = 2 * float(np.max(np.linalg.norm(B - B.mean(axis=0), axis=1)))
    assert float(np.linalg.norm(S.apply(A) - B, axis=1).max()) < 0.02 * diam
    err = []
    for s in st:
        dR = S.apply_pose(got[s].world_from_camera)[:3, :3].T @ truth[s].world_from_camera[:3, :3]
        err.append(math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    # no view folded (a fold is ≈ 180° off); measured: median 0.91°, worst 2.1–2.3° (the
    # demo's GCP alignment and ICP bring its structure photos to 0.44° median)
    print(f"virtual ring: rotation error median {np.median(err):.2f}°, max {max(err):.2f}°")
    assert max(err) < 5.0 and float(np.median(err)) < 1.5, err
