"""``unlight demo --poses sfm``: the helpers of demo.sfm (fast) and the quick demo end to end (slow).

Fast: the pose errors against known rotations and translations (a mirrored camera counts as
folded), the walking-order names, the poses subset (renamed, scaled to the HDR size), the
previews, the pose report through a known similarity, and the report's rows.
Slow: ``unlight demo --quick --poses sfm`` runs and reports both albedo errors and the pose
errors in demo.json.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _cam(az_deg: float, w: int = 96, h: int = 64) -> Camera:
    a = math.radians(az_deg)
    eye = np.array([20 * math.sin(a), 1.6, -20 * math.cos(a)])
    return Camera(w, h, intrinsics(w, h, 55.0), look_at(eye, np.array([0.0, 3.6, 0.0])))


def _moved(cam: Camera, rot_deg: float, shift: np.ndarray) -> Camera:
    M = cam.world_from_camera.copy()
    M[:3, :3] = _rot_y(rot_deg) @ M[:3, :3]
    M[:3, 3] += shift
    return Camera(cam.width, cam.height, cam.K.copy(), M)


def test_pose_errors_measure_rotation_centre_and_folding():
    from demo.sfm import pose_errors

    truth = {"a": _cam(10), "b": _cam(100), "c": _cam(200)}
    est = {"a": _moved(truth["a"], 2.0, np.array([0.3, 0.0, 0.4])),  # 2°, 0.5 m
           "b": _moved(truth["b"], 0.0, np.zeros(3)),
           "c": _moved(truth["c"], 180.0, np.zeros(3))}  # mirrored: folded
    r = pose_errors(est, {**truth, "d": _cam(300)})
    assert r["photos"]["a"]["rotation_deg"] == pytest.approx(2.0, abs=1e-6)
    assert r["photos"]["a"]["centre_m"] == pytest.approx(0.5, abs=1e-9)
    assert r["photos"]["c"]["rotation_deg"] == pytest.approx(180.0, abs=1e-6)
    assert r["folded"] == ["c"] and r["missing"] == ["d"] and r["n"] == 3
    # the medians and maxima leave the folded photo out
    assert r["rotation_deg_max"] == pytest.approx(2.0, abs=1e-6)
    assert r["centre_m_median"] == pytest.approx(0.25, abs=1e-9)


def test_pose_errors_refuse_an_unknown_photo():
    from demo.sfm import pose_errors
    from rigs.errors import DemoError

    with pytest.raises(DemoError, match="x"):
        pose_errors({"x": _cam(0)}, {"a": _cam(0)})


def test_walk_names_sort_in_azimuth_order():
    from demo.sfm import azimuth_deg, walk_name
    from sim.sfm_views import ring_cameras
    from sim.world import structure_camera

    ring = ring_cameras(24, 96, 64)
    assert [azimuth_deg(c) for c in ring] == pytest.approx([7.5 + 15 * k for k in range(24)])
    named = {walk_name(c, f"sfm_{i:03d}"): azimuth_deg(c) for i, c in enumerate(ring)}
    for v in range(3):
        c = structure_camera(v, 96, 64)
        named[walk_name(c, f"{v:04d}")] = azimuth_deg(c)
    az = [named[k] for k in sorted(named)]
    assert az == sorted(az) and len(az) == 27
    assert walk_name(structure_camera(1, 96, 64), "0004") == "a2250_0004"


def test_subset_poses_renames_and_scales(tmp_path):
    from demo.sfm import subset_poses
    from rigs.errors import DemoError
    from scene.poses import read_poses, read_report, write_poses

    cams = {"a0200_0000": _cam(20, 288, 192), "a0075_sfm_000": _cam(7.5, 288, 192)}
    pts = np.random.default_rng(0).normal(size=(20, 3))
    write_poses(tmp_path / "rec", cams, points=pts, report={"frame": "sfm"},
                info={"a0200_0000": {"reprojection_px": 0.6}})
    out = subset_poses(tmp_path / "rec", tmp_path / "poses", {"a0200_0000": "0000", "a1350_0001": "0001"}, 1 / 3)
    assert out == {"written": ["0000"], "missing": ["0001"]}
    got = read_poses(tmp_path / "poses")
    assert sorted(got) == ["0000"]
    c = got["0000"]
    assert (c.width, c.height) == (96, 64)
    assert np.allclose(c.K, _cam(20, 96, 64).K)
    assert np.allclose(c.world_from_camera, cams["a0200_0000"].world_from_camera)
    rep = read_report(tmp_path / "poses")
    assert rep["frame"] == "sfm" and rep["photos"]["0000"]["reprojection_px"] == pytest.approx(0.2)
    assert (tmp_path / "poses" / "points.ply").is_file()
    with pytest.raises(DemoError, match="none of the session"):
        subset_poses(tmp_path / "rec", tmp_path / "p2", {"nope": "0000"}, 1.0)


def test_previews_are_upsampled_8bit_photos(tmp_path):
    cv2 = pytest.importorskip("cv2")
    pytest.importorskip("OpenEXR")
    from calibrate.exr import write_exr
    from demo.sfm import write_previews

    img = np.zeros((16, 24, 3), np.float32)
    img[4:12, 6:18] = 0.5
    write_exr(tmp_path / "0000.exr", img)
    paths = write_previews({"0000": tmp_path / "0000.exr"}, {"0000": "a0200_0000"}, tmp_path / "v", 3)
    png = cv2.imread(str(paths["0000"]), cv2.IMREAD_UNCHANGED)
    assert paths["0000"].name == "a0200_0000.png" and png.shape == (48, 72, 3) and png.dtype == np.uint8
    # the bright block stays where it was, at 3× (pixel centres kept)
    assert png[24, 36].min() > 200 and png[2, 2].max() < 10


def test_pose_report_through_a_known_similarity(tmp_path):
    from demo.sfm import sfm_pose_report
    from scene.poses import write_poses
    from scene.similarity import Similarity

    truth = {"a0200_0000": _cam(20), "a0075_sfm_000": _cam(7.5), "a1350_0001": _cam(135)}
    to_sfm = Similarity(0.5, _rot_y(30.0), np.array([1.0, 2.0, 3.0]))
    rec = {k: to_sfm.apply_camera(c) for k, c in truth.items() if k != "a1350_0001"}
    write_poses(tmp_path / "rec", rec, report={"frame": "sfm"})
    back = to_sfm.inverse()
    build = {"alignment": {"similarity": back.to_dict(), "rms_m": 0.01}, "refused": {"0001": "why"}}
    sfm = {"reconstruction": tmp_path / "rec", "truth": truth,
           "structure": {"0000": "a0200_0000", "0001": "a1350_0001"},
           "views": 1, "size": [96, 64], "overlap": 12}
    r = sfm_pose_report(sfm, build)
    assert r["registered"] == 2 and r["photos"] == 3 and r["unregistered"] == ["a1350_0001"]
    assert r["all"]["rotation_deg_max"] < 1e-6 and r["all"]["centre_m_max"] < 1e-9
    assert r["structure"]["n"] == 1 and r["structure"]["missing"] == ["0001"]
    assert r["refused"] == {"0001": "why"} and r["similarity_from"] == "gcp"


def test_report_rows_put_both_albedo_errors_side_by_side():
    from demo.report import sfm_albedo_rows, sfm_pose_rows, sfm_text

    sfm = {"albedo": {"median": 0.12, "p90": 0.5, "coverage": 0.8}, "n_photos": 7, "n_photos_true": 9,
           "albedo_true_poses": {"median": 0.1, "p90": 0.4, "coverage": 0.85},
           "poses": {"photos": 33, "views": 24, "size": [576, 384], "overlap": 12, "similarity_from": "icp",
                     "all": {"n": 33, "folded": [], "folded_deg": 10.0, "missing": [], "rotation_deg_median": 1.5,
                             "rotation_deg_max": 3.0, "centre_m_median": 0.3, "centre_m_max": 0.9},
                     "structure": {"n": 9, "folded": [], "missing": [], "rotation_deg_median": 1.0,
                                   "rotation_deg_max": 2.0, "centre_m_median": 0.2, "centre_m_max": 0.4},
                     "refused": {"0001": "GCP reprojection RMS 4 px"}, "unregistered": []}}
    rows = sfm_albedo_rows(sfm)
    assert rows[0][2] == "10.00 %" and rows[1][2] == "12.00 %" and rows[1][1] == 7 and rows[0][1] == 9
    prow = sfm_pose_rows(sfm)
    assert prow[0][1] == "33/33" and prow[1][1] == "9/9" and prow[0][6] == "900 mm"
    assert "0001: GCP" in sfm_text(sfm)


def test_demo_refuses_an_unknown_poses_source():
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "demo", "--poses", "gps", "--out", "/nonexistent/x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--poses" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_quick_demo_with_sfm_poses(tmp_path):
    pytest.importorskip("mitsuba")
    pytest.importorskip("pycolmap")
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "unlight_cli", "demo", "--quick", "--poses", "sfm", "--out", str(out),
                        "--no-browser-check"], capture_output=True, text=True, timeout=2400)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    d = json.loads((out / "demo.json").read_text())
    assert d["poses"] == "sfm"
    s = d["metrics"]["sfm"]
    for run in ("albedo", "albedo_true_poses"):
        assert s[run]["median"] is not None and 0 <= s[run]["median"] < 1
        assert 0 < s[run]["coverage"] <= 1
    assert s["albedo_true_poses"]["median"] == pytest.approx(d["metrics"]["albedo"]["median"])
    p = s["poses"]
    assert p["registered"] >= 0.8 * p["photos"]
    assert p["all"]["rotation_deg_median"] is not None and p["all"]["rotation_deg_median"] < 10
    assert s["n_photos"] >= 1 and (out / "sfm" / "solve" / "albedo.exr").is_file()
    assert "true poses vs structure-from-motion" in r.stdout
    assert "Poses from structure-from-motion" in (out / "report.html").read_text()
