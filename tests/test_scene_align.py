"""GCP triangulation and the SfM → world similarity, against the virtual temple's ground truth.

The true cameras are 24-megapixel views around the temple (as in the field); a known
similarity moves them into an "SfM frame"; sim.gcp places the temple's targets and picks them
in the true cameras (visible ones only). Aligning must give the similarity back: to 1e-6
without pick noise, within millimetres with 0.3 px of it; collinear GCPs are refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at
from scene.align import AlignError, align_to_gcps, icp_refine, triangulate
from scene.gcp import GroundControlPoint, Pick
from scene.similarity import Similarity


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


@pytest.fixture(scope="module")
def temple():
    from sim.building import build_temple

    return build_temple("low")


def _true_cameras(n=8, w=6000, h=4000, dist=None):
    cams = {}
    for k in range(n):
        az = math.radians(360.0 * k / n + 10)
        eye = np.array([19 * math.sin(az), 1.6 + 0.3 * (k % 3), -19 * math.cos(az)])
        d = np.zeros(5) if dist is None else np.asarray(dist, float)
        cams[f"IMG_{k:04d}"] = Camera(w, h, intrinsics(w, h, 55.0), look_at(eye, np.array([0.0, 3.6, 0.0])), d)
    return cams


# the "reconstruction's" frame: world = S(sfm), S a known similarity
S_TRUE = Similarity(2.7, _rot([0.3, 1.0, -0.2], 117.0), np.array([4.0, -1.5, 12.0]))


def _to_sfm(cams):
    inv = S_TRUE.inverse()
    return {k: inv.apply_camera(c) for k, c in cams.items()}


def _close(a: Similarity, b: Similarity):
    return (abs(a.scale / b.scale - 1), float(np.abs(a.R - b.R).max()), float(np.abs(a.t - b.t).max()))


def test_gcps_are_on_the_surface_and_seen(temple):
    from sim.gcp import gcp_picks, temple_gcps

    pts = temple_gcps(temple)
    assert len(pts) >= 12
    P = np.array([p for _, p in pts])
    lo, hi = P.min(0), P.max(0)
    assert hi[1] - lo[1] > 5 and hi[0] - lo[0] > 14 and hi[2] - lo[2] > 6  # well spread
    gcps = gcp_picks(temple, _true_cameras(), noise_px=0.0)
    assert sum(len(g.picks) >= 2 for g in gcps) >= 12
    # occlusion is real: no camera sees every target (the temple hides its far side)
    assert all(len(g.picks) < 8 for g in gcps)


def test_similarity_recovered_without_noise(temple):
    from sim.gcp import gcp_picks

    true = _true_cameras(dist=[-0.08, 0.02, 1e-4, -2e-4, 0.0])
    gcps = gcp_picks(temple, true, noise_px=0.0)
    al = align_to_gcps(_to_sfm(true), gcps)
    ds, dR, dt = _close(al.similarity, S_TRUE)
    assert ds < 1e-6 and dR < 1e-6 and dt < 1e-6, (ds, dR, dt)
    assert max(g["residual_m"] for g in al.gcps) < 1e-6
    assert max(p["max_px"] for p in al.photos.values()) < 1e-4


def test_similarity_within_mm_with_pick_noise(temple):
    from sim.gcp import gcp_picks

    true = _true_cameras()
    gcps = gcp_picks(temple, true, noise_px=0.3, rng=np.random.default_rng(7))
    al = align_to_gcps(_to_sfm(true), gcps)
    # the aligned camera centres within millimetres of the truth
    err = max(np.linalg.norm(al.similarity.apply_camera(c).position - true[k].position)
              for k, c in _to_sfm(true).items())
    print(f"GCP RMS {1000 * al.rms_m:.2f} mm, camera centres within {1000 * err:.2f} mm, "
          f"scale error {abs(al.similarity.scale / S_TRUE.scale - 1):.2e}")
    assert err < 0.005, err
    assert al.rms_m < 0.005
    # reprojection of the survey through the aligned cameras: about the pick noise
    assert max(p["rms_px"] for p in al.photos.values()) < 1.0


def test_triangulation_needs_two_picks():
    cams = _true_cameras(2)
    g = GroundControlPoint("a", np.zeros(3), (Pick("IMG_0000", 10.0, 10.0),), 3)
    with pytest.raises(AlignError, match=r"GCP a \(line 3\): needs picks in at least 2 photos"):
        triangulate(cams, g)


def test_one_viewpoint_is_no_baseline():
    """The same viewpoint under two lightings: the rays coincide, the point is refused."""
    cams = _true_cameras(2)
    same = {"a": cams["IMG_0000"], "b": cams["IMG_0000"]}
    X = np.array([1.0, 2.0, 0.5])
    uv = same["a"].project(X)[0][0]
    g = GroundControlPoint("p", X, (Pick("a", *uv), Pick("b", *(uv + 0.3))), 5)
    with pytest.raises(AlignError, match=r"GCP p \(line 5\): its rays meet at 0\.00° \(< 2°\)"):
        triangulate(same, g)


def test_collinear_gcps_refused(temple):
    true = _true_cameras()
    pts = [np.array([x, 1.0, 3.5]) for x in (-6.0, -2.0, 2.0, 6.0)]  # along the south stylobate edge
    gcps = []
    for i, X in enumerate(pts):
        picks = tuple(Pick(k, *c.project(X)[0][0]) for k, c in true.items() if c.project(X)[1][0] > 0)
        gcps.append(GroundControlPoint(f"p{i}", X, picks, i + 1))
    with pytest.raises(AlignError, match="lie on a line"):
        align_to_gcps(_to_sfm(true), gcps, source="gcp.csv")


def test_icp_pulls_points_onto_the_mesh(temple):
    from scene.align import surface_samples

    pts_world = surface_samples(temple.vertices, temple.faces, 3000, seed=5)
    pts_world = pts_world[pts_world[:, 1] > 0.05]  # the building, not the flat ground
    pts_sfm = S_TRUE.inverse().apply(pts_world)
    # a GCP alignment a few centimetres and a fraction of a degree off
    off = Similarity(1.002, _rot([0, 1, 0], 0.3), np.array([0.03, -0.02, 0.04]))
    start = off.compose(S_TRUE)
    res = icp_refine(start, pts_sfm, temple.vertices, temple.faces, iterations=30, samples=300_000)
    print(f"ICP RMS {1000 * res.rms_before_m:.1f} → {1000 * res.rms_after_m:.1f} mm")
    assert res.rms_after_m < 0.5 * res.rms_before_m
    err = max(np.linalg.norm(res.similarity.apply(pts_sfm[:50]) - pts_world[:50], axis=1))
    assert err < 0.02, err


def test_gcp_csv_reading(tmp_path):
    from scene.gcp import GcpError, read_gcp_csv, write_gcp_csv

    p = tmp_path / "gcp.csv"
    p.write_text("# surveyed 2004-06-15, total station\nname,X,Y,Z,photo,u,v\n\n"
                 "a, 1000, 2000, -500, IMG_0001, 10.5, 20.25, IMG_0002, 30, 40,\n"
                 "b,0,0,0,IMG_0001,1,2\n")
    g = read_gcp_csv(p, units="mm")
    assert [x.name for x in g] == ["a", "b"] and g[0].line == 4
    assert np.allclose(g[0].world, [1.0, 2.0, -0.5]) and len(g[0].picks) == 2
    assert g[0].picks[0] == Pick("IMG_0001", 10.5, 20.25)
    back = read_gcp_csv(write_gcp_csv(tmp_path / "out.csv", g))
    assert np.allclose(back[0].world, g[0].world) and back[0].picks == g[0].picks
    for body, msg in [("a,1,2,3,IMG_1,1,2,IMG_2,3\n", r":1: a: picks come in threes"),
                      ("a,1,2,3,IMG_1,1,2\na,1,2,3,IMG_1,1,2\n", r":2: a: duplicate point name \(also on line 1\)"),
                      ("a,1,2,3,IMG_1,nan,2\n", r":1: a: pick 1 \(IMG_1\): u, v = 'nan', '2' are not finite"),
                      ("a,1,2,3\n", r":1: expected name, X, Y, Z, then at least one photo, u, v pick"),
                      ("# nothing\n", r"no ground control points")]:
        p.write_text(body)
        with pytest.raises(GcpError, match=msg):
            read_gcp_csv(p)
