"""`unlight scene import`: COLMAP (text, binary), OpenSfM, Metashape → camera JSON, and back.

Ground truth: pycolmap's own reconstructions (its projection function, its poses), and for
OpenSfM / Metashape the formats' projection formulas written out here from their docs,
compared with our converted camera's projection of the same points.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rigs.camera import Camera, look_at  # noqa: E402
from scene.poses import read_poses, read_report  # noqa: E402
from scene.reconstruction import (ReconstructionError, axis_angle_to_matrix, read_reconstruction,  # noqa: E402
                                  write_colmap_text)
from unlight_cli import main  # noqa: E402

MODELS = {
    "SIMPLE_PINHOLE": [1280.0, 512.3, 384.9],
    "PINHOLE": [1280.0, 1275.5, 510.2, 386.1],
    "SIMPLE_RADIAL": [1280.0, 512.0, 384.0, 0.05],
    "RADIAL": [1280.0, 511.0, 383.0, 0.05, -0.02],
    "OPENCV": [1280.0, 1275.0, 512.0, 384.0, 0.05, -0.01, 0.001, -0.002],
    "FULL_OPENCV": [1281.0, 1279.0, 513.0, 385.0, 0.04, -0.01, 0.0005, -0.001, 0.003, 0.0, 0.0, 0.0],
}


def _synth(model: str, params, seed: int = 0):
    o = pycolmap.SyntheticDatasetOptions()
    o.camera_model_id = getattr(pycolmap.CameraModelId, model)
    o.camera_params = list(params)
    o.num_rigs = 1
    o.num_frames_per_rig = 6
    o.num_points3D = 60
    pycolmap.set_random_seed(seed)
    return pycolmap.synthesize_dataset(o)


def _max_pose_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max())


@pytest.mark.parametrize("model", list(MODELS))
def test_colmap_text_model_round_trips_within_1e_6(tmp_path, model):
    rec = _synth(model, MODELS[model])
    src = tmp_path / "colmap"
    src.mkdir()
    rec.write_text(str(src))
    out = tmp_path / "poses"
    assert main(["scene", "import", str(src), "-o", str(out)]) == 0
    cams = read_poses(out)
    assert len(cams) == rec.num_reg_images()
    # our cameras against pycolmap's own: pose, and the projection of 3D points (distortion included)
    pts = np.array([p.xyz for p in rec.points3D.values()])
    for im in rec.images.values():
        cam = cams[Path(im.name).stem]
        cfw = np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]])
        assert _max_pose_err(np.linalg.inv(cam.world_from_camera), cfw) < 1e-9
        pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
        pc = pc[pc[:, 2] > 0]
        theirs = rec.cameras[im.camera_id].img_from_cam(pc) - 0.5  # COLMAP pixel centres at +0.5
        ours = cam.project_camera_frame(pc)
        assert np.abs(ours - theirs).max() < 1e-6
    info = json.loads((out / f"{Path(next(iter(rec.images.values())).name).stem}.json").read_text())
    assert info["reprojection_px"] < 1e-6  # synthetic observations are exact
    # … and back: our COLMAP text model, read by pycolmap, equals the original
    back = tmp_path / "back"
    names = {Path(im.name).stem: im.name for im in rec.images.values()}
    write_colmap_text(cams, back, names=names)
    r2 = pycolmap.Reconstruction()
    r2.read_text(str(back))
    worst = 0.0
    for im in rec.images.values():
        im2 = r2.find_image_with_name(im.name)
        assert im2 is not None
        worst = max(worst, _max_pose_err(im.cam_from_world().matrix(), im2.cam_from_world().matrix()))
        c1, c2 = rec.cameras[im.camera_id], r2.cameras[im2.camera_id]
        assert (c1.width, c1.height) == (c2.width, c2.height)
        worst = max(worst, float(np.abs(c1.calibration_matrix() - c2.calibration_matrix()).max()))
        x = np.array([[0.3, -0.2, 1.0], [-0.4, 0.25, 1.0], [0.01, 0.02, 1.0]])
        worst = max(worst, float(np.abs(c1.img_from_cam(x) - c2.img_from_cam(x)).max()))
    assert worst < 1e-6, worst


def test_colmap_binary_equals_text(tmp_path):
    rec = _synth("OPENCV", MODELS["OPENCV"], seed=3)
    (tmp_path / "t").mkdir()
    (tmp_path / "b").mkdir()
    rec.write_text(str(tmp_path / "t"))
    rec.write_binary(str(tmp_path / "b"))
    a, b = read_reconstruction(tmp_path / "t"), read_reconstruction(tmp_path / "b")
    assert (a.format, b.format) == ("colmap-text", "colmap-binary")
    assert set(a.cameras) == set(b.cameras)
    for s in a.cameras:
        assert np.abs(a.cameras[s].world_from_camera - b.cameras[s].world_from_camera).max() < 1e-12
        assert np.abs(a.cameras[s].K - b.cameras[s].K).max() < 1e-9
        assert np.abs(a.cameras[s].dist - b.cameras[s].dist).max() < 1e-12
    assert a.points is not None and b.points is not None and len(a.points) == len(b.points) == 60


def _truth_cameras(n=5, w=800, h=600):
    cams = {}
    for i in range(n):
        az = 2 * math.pi * i / n
        eye = np.array([6 * math.sin(az), 1.5 + 0.2 * i, -6 * math.cos(az)])
        K = np.array([[700.0 + i, 0, 401.3], [0, 702.0 + i, 297.8], [0, 0, 1]])
        dist = np.array([-0.08, 0.02, 0.001, -0.0015, 0.004])
        cams[f"IMG_{i:04d}"] = Camera(w, h, K, look_at(eye, np.zeros(3)), dist)
    return cams


def _points(n=40, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3))


def test_opensfm_brown_and_perspective(tmp_path):
    cams = _truth_cameras()
    X = _points()
    rec = {"cameras": {}, "shots": {}, "points": {str(i): {"coordinates": list(p), "color": [10, 20, 30]}
                                                  for i, p in enumerate(X)}}
    for k, (stem, c) in enumerate(cams.items()):
        s = max(c.width, c.height)
        if k % 2:
            # perspective: one focal, centred principal point, k1 k2
            cam_def = {"projection_type": "perspective", "width": c.width, "height": c.height,
                       "focal": c.fx / s, "k1": c.dist[0], "k2": c.dist[1]}
        else:
            cam_def = {"projection_type": "brown", "width": c.width, "height": c.height, "focal_x": c.fx / s,
                       "focal_y": c.fy / s, "c_x": (c.cx + 0.5 - c.width / 2) / s,
                       "c_y": (c.cy + 0.5 - c.height / 2) / s,
                       "k1": c.dist[0], "k2": c.dist[1], "p1": c.dist[2], "p2": c.dist[3], "k3": c.dist[4]}
        rec["cameras"][f"v{k}"] = cam_def
        cfw = np.linalg.inv(c.world_from_camera)
        R = cfw[:3, :3]
        ang = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(ang))
        rec["shots"][f"{stem}.JPG"] = {"camera": f"v{k}", "rotation": list(axis * ang), "translation": list(cfw[:3, 3])}
    p = tmp_path / "reconstruction.json"
    p.write_text(json.dumps([rec]))
    out = tmp_path / "poses"
    assert main(["scene", "import", str(tmp_path), "-o", str(out)]) == 0
    got = read_poses(out)
    assert set(got) == set(cams)
    for k, (stem, c) in enumerate(cams.items()):
        d = rec["cameras"][f"v{k}"]
        sh = rec["shots"][f"{stem}.JPG"]
        Rw = axis_angle_to_matrix(np.array(sh["rotation"]))
        pc = X @ Rw.T + np.array(sh["translation"])
        x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        r2 = x * x + y * y
        s = max(d["width"], d["height"])
        if d["projection_type"] == "perspective":   # OpenSfM's formula, then its pixel denormalisation
            f = d["focal"] * (1 + d["k1"] * r2 + d["k2"] * r2 * r2)
            xn, yn = f * x, f * y
        else:
            rad = 1 + d["k1"] * r2 + d["k2"] * r2 ** 2 + d["k3"] * r2 ** 3
            xd = x * rad + 2 * d["p1"] * x * y + d["p2"] * (r2 + 2 * x * x)
            yd = y * rad + d["p1"] * (r2 + 2 * y * y) + 2 * d["p2"] * x * y
            xn, yn = d["focal_x"] * xd + d["c_x"], d["focal_y"] * yd + d["c_y"]
        u = xn * s + d["width"] / 2 - 0.5
        v = yn * s + d["height"] / 2 - 0.5
        uv, _ = got[stem].project(X)
        assert np.abs(uv - np.stack([u, v], 1)).max() < 1e-6
    assert read_report(out)["format"] == "opensfm"


def _metashape_xml(cams, chunk_scale=2.0, disabled=(), unaligned=()):
    Rc = axis_angle_to_matrix(np.array([0.1, -0.3, 0.2]))
    tc = np.array([10.0, -2.0, 5.0])
    S = np.eye(4)
    S[:3, :3] = chunk_scale * Rc
    S[:3, 3] = tc
    first = next(iter(cams.values()))
    w, h = first.width, first.height
    f = first.fy
    cal = {"f": f, "cx": first.cx + 0.5 - w / 2, "cy": first.cy + 0.5 - h / 2, "b1": first.fx - first.fy,
           "k1": first.dist[0], "k2": first.dist[1], "k3": first.dist[4],
           "p1": first.dist[3], "p2": first.dist[2]}  # Metashape's P1 is OpenCV's p2
    xml = ['<?xml version="1.0" encoding="UTF-8"?>', '<document version="1.5.0">', '<chunk label="Chunk 1">',
           '<sensors next_id="1"><sensor id="0" label="cam" type="frame">',
           f'<resolution width="{w}" height="{h}"/><calibration type="frame" class="adjusted">',
           f'<resolution width="{w}" height="{h}"/>']
    xml += [f"<{k}>{float(v)!r}</{k}>" for k, v in cal.items()]
    xml += ["</calibration></sensor></sensors>", "<cameras>"]
    Sinv = np.linalg.inv(S)
    for i, (stem, c) in enumerate(cams.items()):
        attrs = f'id="{i}" sensor_id="0" label="{stem}"' + (' enabled="false"' if stem in disabled else "")
        if stem in unaligned:
            xml.append(f"<camera {attrs}/>")
            continue
        T = Sinv @ c.world_from_camera          # chunk-from-camera (carries 1/scale)
        T[:3, :3] *= chunk_scale               # … but a camera transform is rigid in the chunk
        xml.append(f"<camera {attrs}><transform>{' '.join(repr(float(v)) for v in T.ravel())}</transform></camera>")
    xml += ["</cameras>", "<transform>", f"<rotation>{' '.join(repr(float(v)) for v in Rc.ravel())}</rotation>",
            f"<translation>{' '.join(repr(float(v)) for v in tc)}</translation>", f"<scale>{chunk_scale!r}</scale>",
            "</transform>", "</chunk>", "</document>"]
    return "\n".join(xml), S


def test_metashape_xml_with_chunk_transform(tmp_path):
    base = _truth_cameras()
    first = next(iter(base.values()))
    cams = {s: Camera(c.width, c.height, first.K.copy(), c.world_from_camera, first.dist.copy())
            for s, c in base.items()}
    xml, S = _metashape_xml(cams, disabled=("IMG_0003",), unaligned=("IMG_0004",))
    p = tmp_path / "cameras.xml"
    p.write_text(xml)
    out = tmp_path / "poses"
    assert main(["scene", "import", str(p), "-o", str(out)]) == 0
    got = read_poses(out)
    assert set(got) == {"IMG_0000", "IMG_0001", "IMG_0002"}
    rep = read_report(out)
    assert set(rep["skipped"]) == {"IMG_0003", "IMG_0004"}
    X = _points(seed=2)
    for stem, g in got.items():
        c = cams[stem]
        # the camera in the chunk frame, in world units: a rigid pose of the scaled chunk
        # Metashape's own projection (appendix "Camera models") of the chunk-frame points
        T = np.linalg.inv(S) @ c.world_from_camera
        T[:3, :3] *= 2.0
        Xc = (np.linalg.inv(S) @ np.c_[X, np.ones(len(X))].T).T[:, :3]
        pc = (np.linalg.inv(T) @ np.c_[Xc, np.ones(len(X))].T).T[:, :3]
        x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        r2 = x * x + y * y
        k1, k2, k3 = c.dist[0], c.dist[1], c.dist[4]
        P1, P2 = c.dist[3], c.dist[2]
        rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        xd = x * rad + P1 * (r2 + 2 * x * x) + 2 * P2 * x * y
        yd = y * rad + P2 * (r2 + 2 * y * y) + 2 * P1 * x * y
        f, b1 = c.fy, c.fx - c.fy
        u = c.width * 0.5 + (c.cx + 0.5 - c.width / 2) + xd * f + xd * b1 - 0.5
        v = c.height * 0.5 + (c.cy + 0.5 - c.height / 2) + yd * f - 0.5
        uv, _ = g.project(X)
        assert np.abs(uv - np.stack([u, v], 1)).max() < 1e-6
        assert np.abs(g.position - c.position).max() < 1e-9
        assert abs(g.fx - g.fy) > 1  # non-square pixels kept exactly
    assert any("non-square" in n for n in rep["notes"])


# ---------------------------------------------------------------------------- bad input
def _colmap(tmp_path, binary=False):
    rec = _synth("PINHOLE", MODELS["PINHOLE"])
    d = tmp_path / "model"
    d.mkdir()
    (rec.write_binary if binary else rec.write_text)(str(d))
    return d


def _fails(capsys, args, *needles):
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("unlight: error: "), err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def test_bad_reconstructions_one_line_nothing_written(tmp_path, capsys):
    out = tmp_path / "poses"
    junk = tmp_path / "junk.dat"
    junk.write_bytes(b"\x00\x01binary junk")
    _fails(capsys, ["scene", "import", str(junk), "-o", str(out)], "junk.dat", "unknown reconstruction format")
    d = _colmap(tmp_path, binary=True)
    data = (d / "images.bin").read_bytes()
    (d / "images.bin").write_bytes(data[: len(data) // 2])
    _fails(capsys, ["scene", "import", str(d), "-o", str(out)], "images.bin", "truncated")
    t = tmp_path / "t"
    t.mkdir()
    d2 = _colmap(t)
    lines = (d2 / "images.txt").read_text().splitlines()
    i = next(k for k, s in enumerate(lines) if s and not s.startswith("#"))
    tok = lines[i].split()
    tok[8] = "99"
    lines[i] = " ".join(tok)
    (d2 / "images.txt").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["scene", "import", str(d2), "-o", str(out)], "images.txt", "camera 99")
    tok[8] = "1"
    tok[1] = "nan"
    lines[i] = " ".join(tok)
    (d2 / "images.txt").write_text("\n".join(lines) + "\n")
    _fails(capsys, ["scene", "import", str(d2), "-o", str(out)], "images.txt", "not finite")
    cam = [ln if ln.startswith("#") or not ln.strip() else
           " ".join([ln.split()[0], "OPENCV_FISHEYE", *ln.split()[2:8], "0.1", "0", "0", "0"])
           for ln in (d2 / "cameras.txt").read_text().splitlines()]
    cam = "\n".join(cam) + "\n"
    tok[1] = "1"
    lines[i] = " ".join(tok)
    (d2 / "images.txt").write_text("\n".join(lines) + "\n")
    (d2 / "cameras.txt").write_text(cam)
    _fails(capsys, ["scene", "import", str(d2), "-o", str(out)], "cameras.txt", "fisheye")
    o = tmp_path / "reconstruction.json"
    o.write_text(json.dumps([{"cameras": {"c": {"projection_type": "perspective", "width": 10, "height": 10,
                                                 "focal": 1.0}},
                              "shots": {"a/x.jpg": {"camera": "c", "rotation": [0, 0, 0], "translation": [0, 0, 1]},
                                        "b/x.png": {"camera": "c", "rotation": [0, 0, 0], "translation": [0, 0, 2]}}}]))
    _fails(capsys, ["scene", "import", str(o), "-o", str(out)], "reconstruction.json", "same file stem")
    assert not out.exists()


def test_write_colmap_text_refuses_skew(tmp_path):
    c = _truth_cameras(1)["IMG_0000"]
    K = c.K.copy()
    K[0, 1] = 0.5
    with pytest.raises(ReconstructionError, match="skew"):
        write_colmap_text({"a": Camera(c.width, c.height, K, c.world_from_camera)}, tmp_path / "m")
