"""``unlight scene build``: a small virtual calibrated session → a scene.json the solver loads.

The session is written the way capture writes it (a journal: header with the rig snapshot,
shot records, frame records up to ``saved`` with the camera's own file names), and its
calibration the way ``calibrate session`` lays it out (``hdr/structure/<shot>.exr``,
``lighting/<shot>/env.exr`` + ``sun.json``, ``calibration.json``) — with synthetic images, so
the test renders nothing: the HDRs show a Gaussian spot where a known world point projects,
through a camera with lens distortion and non-square pixels, and the build must put that
spot where the scene's own (square-pixel, distortion-free) camera projects the point.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigs.camera import Camera, intrinsics, look_at
from scene.similarity import Similarity

LIGHTINGS = ("sunny-morning", "sunny-afternoon", "overcast")
SPOT = np.array([1.0, 2.5, 3.5])  # a world point in front of every view (on the south colonnade)
HDR_W, HDR_H = 192, 128


def _camera(k: int, w=HDR_W, h=HDR_H, dist=None, aspect=1.0) -> Camera:
    az = math.radians(150 + 30 * k)
    eye = np.array([19 * math.sin(az), 1.6 + 0.4 * k, -19 * math.cos(az)])
    K = intrinsics(w, h, 55.0)
    K[1, 1] *= aspect
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    return Camera(w, h, K, look_at(eye, np.array([0.0, 3.6, 0.0])), d)


def _spot_image(cam: Camera, sigma_px=2.5) -> np.ndarray:
    """(H, W, 3) HDR: 0.2 + a Gaussian spot at the (distorted) projection of SPOT."""
    uv = cam.project(SPOT)[0][0]
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    g = np.exp(-((jj - uv[0]) ** 2 + (ii - uv[1]) ** 2) / (2 * sigma_px ** 2))
    return np.repeat((0.2 + 5.0 * g)[..., None], 3, axis=2).astype(np.float32)


def make_session(root: Path, cams: dict[int, Camera], *, probe_known=True, yaw_deg=0.0,
                 sun_noise_deg=0.0, hdr_width: int | None = None) -> tuple[Path, Path]:
    """A calibrated virtual session with one structure photo per entry of ``cams`` (shot →
    Camera, as shot; the HDR ``hdr_width`` wide, default the camera's); returns (session, mesh)."""
    from calibrate.exr import write_exr
    from rigs.atomic import atomic_write_json
    from rigs.lighting import Sun, save_sun
    from rigs.model import load_rig, preset_path
    from rigs.session import Journal, raw_path
    from scene.probe import rotate_env, rotation_y
    from sim.building import build_temple, write_ply
    from sim.probe import default_probe_camera
    from sim.sky import lighting

    rig = load_rig(preset_path("virtual"))
    site = {"latitude_deg": rig.site.latitude_deg, "longitude_deg": rig.site.longitude_deg,
            "elevation_m": rig.site.elevation_m, "utc_offset_h": rig.site.utc_offset_h}
    S = root / "S"
    S.mkdir(parents=True)
    cal = S / "calibrated"
    j = Journal(S / "journal.jsonl")
    j.append({"type": "session", "version": 1, "rig": rig.to_dict(), "plan": "sunny", "shots": len(cams),
               "simulate": True, "quality": "test", "seed": 0})
    R = rotation_y(-yaw_deg)  # world → the probe's frame
    rng = np.random.default_rng(3)
    for shot, cam in cams.items():
        name = LIGHTINGS[shot % len(LIGHTINGS)]
        L = lighting(name, width=64, height=32, site=site)
        rec = {"type": "shot", "shot": shot, "lighting": name,
               "cameras": {"structure": cam.to_dict()}}
        if probe_known:
            rec["cameras"]["probe"] = default_probe_camera(96, 72, position=(-14.0, 1.2, 16.0)).to_dict()
        if "when" in L.meta:
            rec["time"] = L.meta["when"]
        j.append(rec)
        for role in ("structure", "probe"):
            for frame in range(2):
                base = {"shot": shot, "frame": frame, "camera": role}
                j.append({"type": "planned", **base, "requested": {"exposure_s": "1/250"}})
                j.append({"type": "fired", **base, "trigger": None})
                j.append({"type": "matched", **base, "handle": 100 * shot + frame,
                          "object": {"filename": f"IMG_{role[0]}{shot:02d}{frame}.CR2"}})
                j.append({"type": "saved", **base, "file": raw_path(role, shot, frame, "dng"),
                          "sha256": "0" * 64, "size": 1, "ext": "dng"})
        img = _spot_image(cam if hdr_width is None else cam.scaled(hdr_width / cam.width))
        clipped = np.zeros(img.shape[:2], bool)
        clipped[:2, :2] = True
        write_exr(cal / "hdr" / "structure" / f"{shot:04d}.exr", img, channels={"clipped": clipped})
        d = cal / "lighting" / f"{shot:04d}"
        d.mkdir(parents=True)
        write_exr(d / "env.exr", rotate_env(L.env, R), channels={"mask": np.zeros(L.env.shape[:2], bool)})
        if L.sun is not None:
            to_sun = R @ np.asarray(L.sun.to_sun)
            if sun_noise_deg:
                to_sun = to_sun + rng.normal(0, math.radians(sun_noise_deg), 3)
            save_sun(d / "sun.json", Sun(tuple(to_sun), L.sun.irradiance))
    j.append({"type": "complete", "frames": 4 * len(cams)})
    j.close()
    atomic_write_json(cal / "calibration.json", {"session": str(S), "shots": {}, "lighting": {}})
    mesh = root / "mesh.ply"
    write_ply(build_temple("low"), mesh)
    return S, mesh


def _poses(root: Path, cams: dict[str, Camera], frame="world", points=None) -> Path:
    from scene.poses import write_poses

    return write_poses(root / "poses", cams, points=points, report={"frame": frame, "source": "test"})


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "unlight_cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])


def _spot_centroid(img: np.ndarray, around: np.ndarray, r=8) -> np.ndarray:
    x0, y0 = int(round(around[0])), int(round(around[1]))
    win = img[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1, 1] - 0.2
    win = np.where(np.isfinite(win) & (win > 0.05), win, 0)
    jj, ii = np.meshgrid(np.arange(x0 - r, x0 + r + 1), np.arange(y0 - r, y0 + r + 1))
    return np.array([(win * jj).sum() / win.sum(), (win * ii).sum() / win.sum()])


def test_build_from_world_poses_via_cli(tmp_path):
    from solve.io import load_scene_json

    cams = {k: _camera(k) for k in range(3)}
    S, mesh = make_session(tmp_path, cams)
    # three naming rules: the HDR stem, a frame file stem, the camera's own file name
    poses = _poses(tmp_path, {"0000": cams[0], "0001_01": cams[1], "IMG_s020": cams[2]})
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--texture", 256, "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["n_photos"] == 3 and rep["refused"] == {}
    assert {e["mode"] for e in rep["lighting"].values()} == {"pose"}
    si = load_scene_json(out / "scene.json")
    assert si.texture_size == (256, 256) and len(si.photos) == 3
    assert [p.name for p in si.photos] == ["0000", "0001_01", "IMG_s020"]
    assert si.photos[2].lighting.sun is None  # shot 2 is overcast
    assert si.photos[0].clipped is not None and si.photos[0].clipped[:2, :2].all()
    # a distortion-free square-pixel photo is copied byte for byte
    assert (out / "photos" / "0000.exr").read_bytes() == (S / "calibrated/hdr/structure/0000.exr").read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".SCENE")]  # no temp folder left
    # a rebuild replaces the scene (atomically)
    from scene.build import build_scene

    build_scene(S, mesh=mesh, poses=poses, out=out, texture=128)
    assert json.loads((out / "scene.json").read_text())["texture"]["width"] == 128


def test_distorted_non_square_photo_resampled(tmp_path):
    from scene.build import build_scene
    from solve.io import load_scene_json

    dist = [-0.25, 0.08, 0.002, -0.001, 0.0]
    cams = {0: _camera(0, dist=dist, aspect=1.08), 1: _camera(1, dist=dist)}
    S, mesh = make_session(tmp_path, cams)
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()})
    # the masks follow the same map
    import cv2

    (tmp_path / "masks").mkdir()
    m = np.full((HDR_H, HDR_W), 255, np.uint8)
    m[:, :20] = 0
    cv2.imwrite(str(tmp_path / "masks" / "0000.png"), m)
    rep = build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", texture=128, masks=tmp_path / "masks")
    si = load_scene_json(tmp_path / "SCENE" / "scene.json")
    for ph in si.photos:
        cam = ph.camera
        assert cam.fx == pytest.approx(cam.fy) and not np.any(cam.dist)
        want = cam.project(SPOT)[0][0]
        got = _spot_centroid(ph.image, want)
        print(ph.name, cam.width, cam.height, "spot error px", np.linalg.norm(got - want))
        assert np.linalg.norm(got - want) < 0.1, (ph.name, got, want)
    assert si.photos[0].camera.height == round(HDR_H * 1 / 1.08)  # fy = 1.08 fx: rows resampled
    assert rep["photos"]["0000"]["resampled"] and 0 <= rep["photos"]["0000"]["invalid_fraction"] < 0.5
    assert si.photos[0].mask is not None and not si.photos[0].mask[:, :10].any() and si.photos[0].mask[:, 40:].all()
    assert si.photos[1].mask is None


def test_gcp_alignment_and_icp(tmp_path):
    from scene.align import surface_samples
    from scene.build import build_scene
    from sim.building import build_temple
    from sim.gcp import write_temple_gcp_csv

    # photos as shot at 1920×1280, calibrated HDRs at 192×128 (the build scales the cameras)
    big = {k: _camera(k, 1920, 1280) for k in range(3)}
    small = {k: _camera(k) for k in range(3)}
    S, mesh = make_session(tmp_path, small)
    temple = build_temple("low")
    stems = {f"{k:04d}": c for k, c in big.items()}
    gcp = write_temple_gcp_csv(tmp_path / "gcp.csv", temple, stems, noise_px=0.3, seed=1)
    sim = Similarity(0.37, np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]), np.array([3.0, 1.0, -2.0]))
    inv = sim.inverse()
    pts = surface_samples(temple.vertices, temple.faces, 4000, seed=2)
    pts = pts[pts[:, 1] > 0.05]
    poses = _poses(tmp_path, {k: inv.apply_camera(c) for k, c in stems.items()}, frame="sfm",
                   points=inv.apply(pts))
    rep = build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", gcp=gcp, icp=True, texture=128)
    al = rep["alignment"]
    print(f"GCPs {len(al['gcps'])}, RMS {1000 * al['rms_m']:.1f} mm; ICP {1000 * rep['icp']['rms_before_m']:.1f} "
          f"→ {1000 * rep['icp']['rms_after_m']:.1f} mm")
    assert len(al["gcps"]) >= 5 and al["rms_m"] < 0.05
    assert rep["icp"]["rms_after_m"] <= rep["icp"]["rms_before_m"] + 1e-9
    for k, c in small.items():
        got = json.loads((tmp_path / "SCENE" / "cameras" / f"{k:04d}.json").read_text())
        pos = np.asarray(got["world_from_camera"])[:3, 3]
        assert np.linalg.norm(pos - c.position) < 0.05


def test_sim_gcp_then_build_via_cli(tmp_path):
    """The worked example of docs/field-guide.md at test size: ``sim gcp`` (targets, picks, a
    mesh and poses in an SfM frame) → ``scene build --gcp --icp``."""
    cams = {k: _camera(k, 1920, 1280) for k in range(3)}
    S, _ = make_session(tmp_path, cams, hdr_width=HDR_W)
    r = _cli("sim", "gcp", S, "-o", tmp_path / "gcp.csv", "--mesh-out", tmp_path / "temple.ply",
             "--poses-out", tmp_path / "POSES", "--seed", 4)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "POSES" / "poses.json").read_text())["frame"] == "sfm"
    r = _cli("scene", "build", S, "--mesh", tmp_path / "temple.ply", "--poses", tmp_path / "POSES",
             "--gcp", tmp_path / "gcp.csv", "--icp", "--texture", 64, "-o", tmp_path / "SCENE", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["alignment"]["rms_m"] < 0.02 and rep["icp"]["rms_after_m"] < 0.02
    for k, c in cams.items():
        got = json.loads((tmp_path / "SCENE" / "cameras" / f"{k:04d}.json").read_text())
        assert np.linalg.norm(np.asarray(got["world_from_camera"])[:3, 3] - c.position) < 0.03
    r = _cli("sim", "gcp", tmp_path / "nowhere", "-o", tmp_path / "g2.csv")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and not (tmp_path / "g2.csv").exists()


@pytest.mark.parametrize("yaw", [37.3, -141.0])
def test_probe_yaw_from_the_sun(tmp_path, yaw):
    """The lighting comes in the probe's frame (an unknown heading): the sun and the ephemeris
    give the yaw back within 0.5°, the env is resampled into the world frame, the overcast
    shot takes the sunny shots' yaw."""
    from calibrate.exr import read_exr
    from scene.build import build_scene
    from sim.sky import lighting

    cams = {k: _camera(k) for k in range(3)}
    S, mesh = make_session(tmp_path, cams, probe_known=False, yaw_deg=yaw, sun_noise_deg=0.15)
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()})
    rep = build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", texture=64)
    modes = {k: e["mode"] for k, e in rep["lighting"].items()}
    assert modes == {"0000": "sun", "0001": "sun", "0002": "sunny-shot"}
    for k, e in rep["lighting"].items():
        err = (e["yaw_deg"] - yaw + 180) % 360 - 180
        print(k, e["mode"], f"yaw {e['yaw_deg']:.3f} (error {err:.3f}°)", e.get("residual_deg"))
        assert abs(err) < 0.5
    for k, name in enumerate(LIGHTINGS[:2]):
        L = lighting(name, width=64, height=32, site={"latitude_deg": 37.9715, "longitude_deg": 23.7267,
                                                         "elevation_m": 150, "utc_offset_h": 3})
        env, _ = read_exr(tmp_path / "SCENE" / "lighting" / f"{k:04d}" / "env.exr")
        rel = np.abs(env - L.env).mean(axis=2) / np.maximum(L.env.mean(axis=2), 1e-6)
        assert np.median(rel[2:-2]) < 0.03, np.median(rel)
        sun = json.loads((tmp_path / "SCENE" / "lighting" / f"{k:04d}" / "sun.json").read_text())
        ang = math.degrees(math.acos(min(1.0, float(np.dot(sun["to_sun"], L.sun.to_sun)))))
        assert ang < 0.5


def test_probe_yaw_explicit_and_missing(tmp_path):
    from scene.build import BuildError, build_scene

    cams = {2: _camera(2)}  # the overcast shot alone: nothing gives the yaw
    S, mesh = make_session(tmp_path, cams, probe_known=False, yaw_deg=20.0)
    poses = _poses(tmp_path, {"0002": cams[2]})
    with pytest.raises(BuildError, match=r"shot 0002: overcast .* give --probe-yaw DEG"):
        build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", texture=64)
    rep = build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", texture=64, probe_yaw_deg=20.0)
    assert rep["lighting"]["0002"]["mode"] == "explicit"


# -------------------------------------------------------------------------- bad input, via the CLI


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    cams = {k: _camera(k) for k in range(2)}
    S, mesh = make_session(root, cams)
    return root, S, mesh, cams


def _fails(r, pattern, out: Path):
    import re

    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("unlight: error: "), r.stderr
    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def test_bad_photos_not_in_the_session(small_session, tmp_path):
    root, S, mesh, cams = small_session
    poses = _poses(tmp_path, {"0000": cams[0], "IMG_9999": cams[1], "DSC_0001": cams[1]})
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--texture", 64, "-o", out)
    _fails(r, r"2 of 3 photos are not structure photos of the session .*: DSC_0001, IMG_9999", out)


def test_bad_collinear_gcps(small_session, tmp_path):
    root, S, mesh, cams = small_session
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()}, frame="sfm")
    lines = ["name,X,Y,Z,photo,u,v,photo,u,v"]
    for i, x in enumerate((-4.0, -1.0, 2.0, 5.0)):
        X = np.array([x, 1.0, 3.5])
        (u0, v0), (u1, v1) = cams[0].project(X)[0][0], cams[1].project(X)[0][0]
        lines.append(f"g{i},{x},1.0,3.5,0000,{u0},{v0},0001,{u1},{v1}")
    (tmp_path / "gcp.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--gcp", tmp_path / "gcp.csv",
             "--texture", 64, "-o", out)
    _fails(r, r"gcp\.csv: GCPs g0, g1, g2, g3: the .* points lie on a line", out)


def test_bad_gcp_row(small_session, tmp_path):
    root, S, mesh, cams = small_session
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()}, frame="sfm")
    (tmp_path / "gcp.csv").write_text("# survey\nname,X,Y,Z,photo,u,v\na,1,2,3,0000,10,20\nb,1,two,3,0000,1,2\n")
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "--gcp", tmp_path / "gcp.csv", "-o", out)
    _fails(r, r"gcp\.csv:4: b: Y = 'two' is not a finite number", out)


def test_bad_mesh_with_nan_vertices(small_session, tmp_path):
    from sim.building import build_temple, write_ply

    root, S, mesh, cams = small_session
    m = build_temple("low")
    m.vertices = m.vertices.copy()
    m.vertices[7] = np.nan
    bad = write_ply(m, tmp_path / "nan.ply")
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()})
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", bad, "--poses", poses, "--texture", 64, "-o", out)
    _fails(r, r"nan\.ply: 1 of \d+ vertices are NaN or infinite \(first: vertex 7\b", out)


def test_bad_session_not_calibrated(small_session, tmp_path):
    import shutil

    root, S, mesh, cams = small_session
    S2 = tmp_path / "S2"
    shutil.copytree(S, S2, ignore=shutil.ignore_patterns("calibrated"))
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()})
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S2, "--mesh", mesh, "--poses", poses, "-o", out)
    _fails(r, r"S2: not calibrated .*calibration\.json is missing\): run 'unlight calibrate session", out)


def test_bad_sfm_poses_without_gcps(small_session, tmp_path):
    root, S, mesh, cams = small_session
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()}, frame="sfm")
    out = tmp_path / "SCENE"
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "-o", out)
    _fails(r, r"reconstruction's own frame .* give --gcp gcp\.csv", out)


def test_bad_out_is_the_session(small_session, tmp_path):
    root, S, mesh, cams = small_session
    poses = _poses(tmp_path, {f"{k:04d}": c for k, c in cams.items()})
    r = _cli("scene", "build", S, "--mesh", mesh, "--poses", poses, "-o", S)
    assert r.returncode == 1 and "-o must not be (or contain) an input" in r.stderr, r.stderr
    assert (S / "journal.jsonl").is_file() and (S / "calibrated" / "calibration.json").is_file()


def test_photo_over_the_reprojection_threshold_refused(tmp_path):
    """A photo whose pose is 0.4° off (its SfM registration went wrong) is refused by name;
    the others make the scene."""
    from scene.build import build_scene
    from scene.probe import rotation_y
    from sim.building import build_temple
    from sim.gcp import write_temple_gcp_csv

    big = {k: _camera(k, 1920, 1280) for k in range(4)}
    S, mesh = make_session(tmp_path, big, hdr_width=HDR_W)
    stems = {f"{k:04d}": c for k, c in big.items()}
    gcp = write_temple_gcp_csv(tmp_path / "gcp.csv", build_temple("low"), stems, noise_px=0.3, seed=2)
    bad = stems["0003"]
    M = bad.world_from_camera.copy()
    M[:3, :3] = rotation_y(0.4) @ M[:3, :3]
    posed = dict(stems, **{"0003": Camera(bad.width, bad.height, bad.K, M)})
    poses = _poses(tmp_path, posed, frame="sfm")
    rep = build_scene(S, mesh=mesh, poses=poses, out=tmp_path / "SCENE", gcp=gcp, texture=64,
                      max_reprojection_px=3.0)
    print({k: round(v["rms_px"], 2) for k, v in rep["alignment"]["photos"].items()})
    assert list(rep["refused"]) == ["0003"] and "GCP reprojection RMS" in rep["refused"]["0003"]
    assert rep["n_photos"] == 3 and not (tmp_path / "SCENE" / "photos" / "0003.exr").exists()


def test_shot_time_sources():
    from scene.probe import shot_time

    assert shot_time({"time": "2004-06-15T09:30:00+03:00"}).isoformat() == "2004-06-15T09:30:00+03:00"
    t = shot_time({}, utc_offset_h=3, exif_datetime="2004:06:15 09:32:05")
    assert t.isoformat() == "2004-06-15T09:32:05+03:00"
    assert shot_time({"time": "2004-06-15T09:30:00"}) is None  # no UTC offset: not a time
    assert shot_time({}, exif_datetime="2004:06:15 09:32:05") is None  # no site offset
