"""Virtual calibration boards (sim/boards.py) and the lens-distortion step (sim/sensor.py).

The lens step is checked against an independent forward model (rigs.camera.Camera's own
distortion), the rendered boards against their truth through OpenCV's detectors (a corner
where truth.json says it is, to a tenth of a pixel, with no bias: the pixel-centre convention
holds end to end), the poses against their stated ranges, and the command through the CLI.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibrate.intrinsics import detect_board, load_grey, parse_board
from rigs.camera import Camera
from sim.boards import DEFAULT_DIST, board_poses, write_boards
from sim.sensor import LensDistortion, SensorError
from sim.world import structure_camera
from unlight_cli import main

cv2 = pytest.importorskip("cv2")


def _truth_pixels(truth: dict, board) -> list[np.ndarray]:
    cam = Camera(truth["width"], truth["height"], np.array(truth["K"]), np.eye(4), np.array(truth["dist"]))
    obj = board.object_points()
    out = []
    for v in truth["views"]:
        M = np.array(v["camera_from_board"])
        out.append(cam.project_camera_frame(obj @ M[:3, :3].T + M[:3, 3]))
    return out


def test_lens_distortion_inverts_the_forward_model():
    """A ramp image whose values are its own pixel coordinates, through the lens: each photo
    pixel must hold the pinhole coordinates of the ray that distorts onto it."""
    w, h = 200, 150
    K = np.array([[180.0, 0, 97.3], [0, 181.0, 76.1], [0, 0, 1]])
    d = np.array([-0.18, 0.07, 0.0012, -0.0009, -0.01])
    lens = LensDistortion(K, d, (w, h), supersample=3)
    K_src, (ws, hs) = lens.pinhole_frame(scale=2.0)
    jj, ii = np.meshgrid(np.arange(ws, dtype=np.float32), np.arange(hs, dtype=np.float32))
    out = lens.apply(np.dstack([jj, ii, np.zeros_like(jj)]), K_src)
    assert out.shape == (h, w, 3)
    x = (out[..., 0].astype(np.float64) - K_src[0, 2]) / K_src[0, 0]
    y = (out[..., 1].astype(np.float64) - K_src[1, 2]) / K_src[1, 1]
    cam = Camera(w, h, K, np.eye(4), d)
    p = cam.project_camera_frame(np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1))
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    err = np.hypot(p[:, 0] - cols.ravel(), p[:, 1] - rows.ravel())
    assert err.max() < 2e-3, err.max()
    # the pinhole frame covers every ray: no photo pixel reads the replicated border
    assert x.min() > (4 - K_src[0, 2]) / K_src[0, 0] - 1e-9


def test_lens_without_distortion_is_a_resampling_only():
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    lens = LensDistortion(K, np.zeros(5), (64, 48), supersample=2)
    img = np.random.default_rng(0).uniform(0, 1, (48, 64)).astype(np.float32)
    # the same camera as the source: the 2×2 sub-samples at ±¼ px average bilinear neighbours
    out = lens.apply(img, K)
    assert out.shape == img.shape
    assert abs(float(out.mean()) - float(img.mean())) < 0.01
    ramp = np.tile(np.arange(64, dtype=np.float32), (48, 1))
    np.testing.assert_allclose(lens.apply(ramp, K)[:, 1:-1], ramp[:, 1:-1], atol=1e-4)


@pytest.mark.parametrize("dist, message", [
    ([0.1, 0.0, 0.0, 0.0], "expected 5 finite coefficients"),
    ([-3.0, 0.0, 0.0, 0.0, 0.0], "cannot be inverted"),
])
def test_lens_refuses_bad_coefficients(dist, message):
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    with pytest.raises(SensorError, match=message):
        LensDistortion(K, dist, (128, 96)).pinhole_frame()


def test_poses_are_realistic():
    board = parse_board("chessboard:9x6:0.025")
    K = structure_camera(0, 600, 400).K
    cam = Camera(600, 400, K, np.eye(4), np.array(DEFAULT_DIST))
    poses = board_poses(board, cam, 40, np.random.default_rng(5))
    tilts = np.array([p["tilt_deg"] for p in poses])
    fills = np.array([p["fill"] for p in poses])
    assert tilts.max() <= 45.0 + 1e-9 and tilts.max() > 35 and np.median(tilts) > 20
    assert fills.min() > 0.15 and fills.max() <= 0.8 and fills.max() > 0.6
    outline = np.array([[0, 0, 0], [0.25, 0, 0], [0.25, 0.175, 0], [0, 0.175, 0]], np.float64)
    for p in poses:
        px = cam.project_camera_frame(outline @ p["R"].T + p["t"])
        assert np.all((px >= 0) & (px < [600, 400]))
        assert np.allclose(p["R"] @ p["R"].T, np.eye(3), atol=1e-12)


def test_chessboard_png_corners_where_the_truth_says(tmp_path):
    board = parse_board("chessboard:9x6:0.025")
    truth = write_boards(tmp_path, board, views=3, seed=2, fmt="png", size=(480, 320))
    assert json.loads((tmp_path / "truth.json").read_text())["views"] == truth["views"]
    np.testing.assert_allclose(truth["K"], structure_camera(0, 480, 320).K)
    errors = []
    for v, px in zip(truth["views"], _truth_pixels(truth, board)):
        img = cv2.imread(str(tmp_path / v["image"]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (320, 480, 3) and img.dtype == np.uint8
        det = detect_board(load_grey(tmp_path / v["image"]), board)
        assert det.usable, det.reason
        # a chessboard's corner order is ambiguous (180°): match each to the nearest truth
        nearest = np.linalg.norm(det.corners[:, None, :] - px[None], axis=2).argmin(axis=1)
        assert len(set(nearest.tolist())) == board.n_corners
        errors.append(det.corners - px[nearest])
    e = np.concatenate(errors)
    assert np.median(np.hypot(e[:, 0], e[:, 1])) < 0.15
    assert np.all(np.abs(e.mean(axis=0)) < 0.06), e.mean(axis=0)  # no half-pixel slip


def test_charuco_dng_through_the_raw_reader(tmp_path):
    rawpy = pytest.importorskip("rawpy")
    board = parse_board("charuco:7x5:0.04:0.03:DICT_4X4_50")
    truth = write_boards(tmp_path, board, views=2, seed=4, fmt="dng", size=(640, 426), fill=(0.6, 0.8))
    for v, px in zip(truth["views"], _truth_pixels(truth, board)):
        with rawpy.imread(str(tmp_path / v["image"])) as r:
            assert r.raw_image_visible.shape == (426, 640)
        det = detect_board(load_grey(tmp_path / v["image"]), board)
        assert det.usable, det.reason
        err = np.linalg.norm(det.corners - px[det.ids], axis=1)
        assert len(det.ids) >= 12 and np.median(err) < 0.2, (len(det.ids), np.median(err))


def test_cli_writes_photos_and_truth(tmp_path, capsys):
    out = tmp_path / "boards"
    code = main(["sim", "boards", "-o", str(out), "--views", "2", "--size", "320x240", "--format", "png",
                 "--dist=-0.05,0.01,0,0,0", "--seed", "1", "--json"])
    assert code == 0
    truth = json.loads(capsys.readouterr().out)
    assert sorted(p.name for p in out.iterdir()) == ["truth.json", "view_00.png", "view_01.png"]
    assert truth["dist"] == [-0.05, 0.01, 0.0, 0.0, 0.0] and truth["width"] == 320
    assert len(truth["views"]) == 2 and truth["board"]["spec"] == "chessboard:9x6:0.025"


@pytest.mark.parametrize("argv, message", [
    (["--board", "chessboard:9x6"], "expected 3 fields"),
    (["--dist", "0.1,0.2"], "expected 5 finite numbers"),
    (["--size", "321x240"], "must be even"),
    (["--views", "0"], "--views: expected 1..200"),
])
def test_cli_bad_values_exit_2(tmp_path, capsys, argv, message):
    out = tmp_path / "boards"
    assert main(["sim", "boards", "-o", str(out)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()
